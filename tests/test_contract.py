"""The observation contract (vkd_env.contract): one implementation of frame -> observation, carried by
every checkpoint, and the same bytes on every path a frame can take to the policy.

The env, the recorder and the dataset reader carry the env's stacks (test_bags checks the recorded
observations hash-for-hash against the env stepped in process); ``head_node``'s ``frames`` input
converts camera messages itself (test_head_frames). Here: the pure paths byte for byte, and the
contract in checkpoints.
"""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from vkd_env.contract import DEFAULT, MAX_PIXELS, FrameStack, ObservationContract, stack_frames
from vkd_env.envs import PixelEnv
from vkd_env.errors import VkdError
from vkd_env.images import compressed_to_array, frame_to_compressed, frame_to_image, image_to_array
from vkd_policy import checkpoint
from vkd_policy.encoder import random_encoder
from vkd_policy.heads import make_head
from vkd_policy.policy import load_policy, save_head, save_teacher


def _episode(env: str, steps: int = 40, seed: int = 3):
    """(full-size RGB renders, the env's own stacked observations) of one episode, frame-dependent actions."""
    e = PixelEnv(env, renderer="gymnasium", render_mode="rgb_array")
    obs, _ = e.reset(seed=seed)
    renders, stacks = [e.render()], [obs]
    for t in range(steps):
        obs, _, terminated, truncated, _ = e.step(int(obs[-1].sum()) % e.action_space.n)
        renders.append(e.render())
        stacks.append(obs)
        if terminated or truncated:
            break
    e.close()
    return renders, np.stack(stacks)


def _as(encoding: str, rgb: np.ndarray) -> np.ndarray:
    import cv2

    alpha = np.full(rgb.shape[:2] + (1,), 200, np.uint8)
    return {"rgb8": rgb, "8UC3": rgb, "bgr8": rgb[:, :, ::-1], "rgba8": np.concatenate([rgb, alpha], 2),
            "bgra8": np.concatenate([rgb[:, :, ::-1], alpha], 2),
            "mono8": cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY), "8UC1": cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)}[encoding]


@pytest.mark.parametrize("env", ["cartpole", "acrobot"])
def test_every_path_from_a_raw_frame_gives_the_envs_observation_byte_for_byte(env):
    renders, want = _episode(env)
    assert len({o.tobytes() for o in want}) > 5  # the episode moves: equal stacks would prove nothing
    import cv2  # version 1 of the contract, written out: grey by COLOR_RGB2GRAY, then INTER_AREA to 84x84

    np.testing.assert_array_equal(want[:, -1], [cv2.resize(cv2.cvtColor(r, cv2.COLOR_RGB2GRAY), (84, 84),
                                                           interpolation=cv2.INTER_AREA) for r in renders])
    np.testing.assert_array_equal(stack_frames(renders), want)  # the contract applied to the renders
    for encoding in ("rgb8", "8UC3", "bgr8", "rgba8", "bgra8", "mono8", "8UC1"):
        msgs = [frame_to_image(_as(encoding, r), encoding, 10 + k, f"vkd/{env}/0/{k}") for k, r in enumerate(renders)]
        got = stack_frames([image_to_array(m)[0] for m in msgs], encoding=encoding)
        np.testing.assert_array_equal(got, want, err_msg=f"{encoding} message")
    pngs = [frame_to_compressed(r, "rgb8", 10 + k, "x", "png") for k, r in enumerate(renders)]
    decoded = [compressed_to_array(m) for m in pngs]
    assert {enc for _, enc in decoded} == {"bgr8"}
    np.testing.assert_array_equal(stack_frames([a for a, _ in decoded], encoding="bgr8"), want, err_msg="png")
    # an 84x84 grey frame (what env_node publishes as mono8) is used as it is
    newest = [o[-1] for o in want]
    np.testing.assert_array_equal(stack_frames(newest, encoding="mono8"), want)


def test_a_planted_preprocessing_change_is_caught():
    """The check above can fail: BGR read as RGB, or a different interpolation, changes the bytes."""
    import cv2

    renders, want = _episode("cartpole", steps=5)
    swapped = stack_frames([r[:, :, ::-1].copy() for r in renders], encoding="rgb8")
    assert not np.array_equal(swapped, want)
    linear = np.stack([cv2.resize(cv2.cvtColor(r, cv2.COLOR_RGB2GRAY), (84, 84), interpolation=cv2.INTER_LINEAR)
                       for r in renders])
    assert not np.array_equal(linear, want[:, -1])


def test_frame_stack_pads_with_the_reset_frame_oldest_first():
    stack = FrameStack()
    a, b = np.full((84, 84), 1, np.uint8), np.full((84, 84), 2, np.uint8)
    assert (stack.reset(a)[:, 0, 0] == [1, 1, 1, 1]).all()
    assert (stack.push(b)[:, 0, 0] == [1, 1, 1, 2]).all()
    assert (stack.reset(b)[:, 0, 0] == [2, 2, 2, 2]).all()


@pytest.mark.parametrize("bad,what", [
    ((np.zeros((0, 5, 3), np.uint8), "rgb8"), "size"),
    ((np.zeros((4, 4, 3), np.uint8), "yuv422"), "encoding"),
    ((np.zeros((4, 4, 4), np.uint8), "rgb8"), "size"),
    ((np.zeros((4, 4, 3), np.float32), "rgb8"), "dtype"),
])
def test_a_frame_the_contract_cannot_take_is_a_value_error_naming_the_problem(bad, what):
    with pytest.raises(ValueError, match=what):
        DEFAULT.frame(*bad)


def test_message_readers_check_sizes_before_touching_the_data():
    ok = frame_to_image(np.zeros((10, 10, 3), np.uint8), "rgb8", 1, "x")
    cases = {"encoding": dict(encoding="yuv422"), "size": dict(height=0), "step": dict(step=29),
             "data": dict(data=bytes(299))}
    for kind, change in cases.items():
        msg = frame_to_image(np.zeros((10, 10, 3), np.uint8), "rgb8", 1, "x")
        for k, v in change.items():
            setattr(msg, k, v)
        with pytest.raises(ValueError, match=f"^{kind}"):
            image_to_array(msg)
    huge = frame_to_image(np.zeros((1, 1, 3), np.uint8), "rgb8", 1, "x")
    huge.height, huge.width, huge.step = 100_000, 100_000, 300_000
    with pytest.raises(ValueError, match="^size .* over the limit"):
        image_to_array(huge)
    assert image_to_array(ok)[0].shape == (10, 10, 3)
    # a PNG declaring 100000 x 100000 pixels is refused from its header, before OpenCV allocates it
    png = frame_to_compressed(np.zeros((8, 8), np.uint8), "mono8", 1, "x")
    data = bytearray(png.data)
    data[16:24] = (100_000).to_bytes(4, "big") * 2
    png.data = bytes(data)
    with pytest.raises(ValueError, match="over the limit"):
        compressed_to_array(png)
    assert 100_000 * 100_000 >= MAX_PIXELS
    junk = frame_to_compressed(np.zeros((8, 8), np.uint8), "mono8", 1, "x")
    junk.data = b"\x89PNG\r\n\x1a\n" + bytes(40)
    with pytest.raises(ValueError, match="^compressed"):
        compressed_to_array(junk)


def test_the_contract_round_trips_and_refuses_what_it_does_not_know():
    assert ObservationContract.from_dict(DEFAULT.to_dict()) == DEFAULT
    assert ObservationContract.from_dict(None) == DEFAULT
    for change, match in (({"version": 2}, "version 2"), ({"interpolation": "linear"}, "interpolation"),
                          ({"stack": 0}, "stack"), ({"height": "84"}, "height"), ({"shiny": True}, "unknown fields")):
        with pytest.raises(VkdError, match=match):
            ObservationContract.from_dict({**DEFAULT.to_dict(), **change})


def test_checkpoints_carry_the_contract_and_old_ones_load_with_todays(tmp_path):
    enc = random_encoder(0, preprocess="invert_diff")
    head = make_head("d8", 2)
    from vkd_policy.heads import TeacherHead

    t_path = save_teacher(tmp_path / "t.pt", enc, TeacherHead(2), "vkd/CartPolePixels-v0", {})
    meta = checkpoint.load(t_path).metadata
    assert ObservationContract.from_dict(meta["observation"]) == dataclasses.replace(DEFAULT, value="invert_diff")
    policy = load_policy(t_path)
    assert policy.contract.value == "invert_diff"
    # a head written with its teacher's contract, and one from before the field (none): both compose
    h_new = save_head(tmp_path / "new.pt", "d8", head, 2, "vkd/CartPolePixels-v0", meta["encoder_sha256"], str(t_path),
                      {}, observation=policy.contract.to_dict())
    h_old = save_head(tmp_path / "old.pt", "d8", head, 2, "vkd/CartPolePixels-v0", meta["encoder_sha256"], str(t_path), {})
    assert "observation" not in checkpoint.load(h_old).metadata
    obs = np.random.default_rng(0).integers(0, 256, (3, 4, 84, 84), dtype=np.uint8)
    a, b = load_policy(h_new, teacher=t_path), load_policy(h_old, teacher=t_path)
    assert a.contract == b.contract == policy.contract
    np.testing.assert_array_equal(a.logits(obs), b.logits(obs))
    # an old teacher without the field: the default contract with its preprocess
    blob = torch.load(t_path, weights_only=True)
    import json

    old_meta = json.loads(blob["metadata"])
    del old_meta["observation"]
    blob["metadata"] = json.dumps(old_meta)
    torch.save(blob, tmp_path / "old_teacher.pt")
    assert load_policy(tmp_path / "old_teacher.pt").contract == policy.contract
    # a head distilled for other observations than its teacher's is refused by name
    other = dataclasses.replace(policy.contract, value="scale").to_dict()
    h_bad = save_head(tmp_path / "bad.pt", "d8", head, 2, "vkd/CartPolePixels-v0", meta["encoder_sha256"], str(t_path),
                      {}, observation=other)
    with pytest.raises(VkdError, match="distilled for observations"):
        load_policy(h_bad, teacher=t_path)
    # a damaged contract in the metadata is a VkdError naming the file and the field
    bad_meta = dict(old_meta, observation={**DEFAULT.to_dict(), "version": 9, "value": "invert_diff"})
    blob["metadata"] = json.dumps(bad_meta)
    torch.save(blob, tmp_path / "damaged.pt")
    with pytest.raises(VkdError, match="damaged.pt: metadata observation: .*version 9"):
        checkpoint.load(tmp_path / "damaged.pt")


def test_the_shipped_teachers_state_their_contract():
    from vkd_policy import paths

    for env in ("cartpole", "acrobot"):
        policy = load_policy(paths.default_teacher_path(env))
        assert policy.contract.shape == (4, 84, 84) and policy.contract.value == policy.metadata["preprocess"]


def _jpeg_with_a_fake_header(height: int, width: int) -> bytes:
    """A JPEG whose real frame header declares height x width, after a fill byte (legal: libjpeg skips
    it) and a comment that hides a 16x16 frame header where a scanner that took the fill byte for a
    marker would land (the review's bypass of the size check)."""
    import struct

    import cv2

    small = bytes(cv2.imencode(".jpg", np.zeros((16, 16), np.uint8))[1])
    k = small.index(b"\xff\xc0")
    real = bytearray(small)
    real[k + 5:k + 9] = struct.pack(">HH", height, width)
    com_len = 0xFFF0
    payload = bytearray(com_len - 2)
    off = 2 + 2 + ((0xFE << 8) | (com_len >> 8)) - 7
    payload[off:off + 11] = b"\xff\xc0\x00\x0b\x08" + struct.pack(">HH", 16, 16) + b"\x01\x01"
    return bytes(real[:2]) + b"\xff" + b"\xff\xfe" + struct.pack(">H", com_len) + bytes(payload) + bytes(real[2:])


def test_compressed_headers_are_read_as_the_decoder_reads_them():
    from sensor_msgs.msg import CompressedImage

    # a fill byte before a marker does not hide the real (oversized) frame header
    with pytest.raises(ValueError, match="over the limit"):
        compressed_to_array(CompressedImage(format="jpeg", data=_jpeg_with_a_fake_header(8000, 8000)))
    decoded = compressed_to_array(CompressedImage(format="jpeg", data=_jpeg_with_a_fake_header(16, 24)))[0]
    assert decoded.shape[:2] == (16, 24)  # and a JPEG with a fill byte is read, not refused
    # 16-bit PNGs are refused from the header, before decoding
    import cv2

    png16 = bytes(cv2.imencode(".png", np.zeros((16, 16, 4), np.uint16))[1])
    with pytest.raises(ValueError, match="16-bit PNG"):
        compressed_to_array(CompressedImage(format="png", data=png16))
    # hostile marker soup is refused in bounded time
    with pytest.raises(ValueError, match="segments"):
        compressed_to_array(CompressedImage(format="jpeg", data=b"\xff\xd8" + b"\xff\xd0" * 1_000_000))
    # a publisher that packed RGB says so in `format`: decoded as rgb8, the same grey frame
    rgb = np.random.default_rng(1).integers(0, 256, (40, 60, 3), dtype=np.uint8)
    packed = CompressedImage(format="rgb8; png compressed rgb8", data=bytes(cv2.imencode(".png", rgb)[1]))
    pixels, encoding = compressed_to_array(packed)
    assert encoding == "rgb8" and np.array_equal(DEFAULT.frame(pixels, encoding), DEFAULT.frame(rgb, "rgb8"))
