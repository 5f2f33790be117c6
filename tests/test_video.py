"""``vkd video`` and ``vkd bag video``: videos written and read back with OpenCV, frame by frame.

Every decoded frame is compared with the frame it must be, built independently: the env stepped by
:func:`vkd_train.learn.evaluation.trace`'s actions (the full-size render on the left, the env's
observation stack on the right, step, action and logits below), or the bag's own arrays. The codec
is lossy (and halves the colour resolution), so frames are compared by their luma: the pixels whose
grey value is off by more than :data:`OFF`. A true frame has at most a few (measured: 0 or 1 in a whole
frame), a frame shifted by one pixel has hundreds, a caption of the step before or after dozens (the
tests check that the metric sees those). The recorded-bag test records with the real recorder and checks
the new ``/vkd/frame`` topic against the recorded observations.
"""
from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from vkd_env.envs import action_names
from vkd_env.errors import VkdError as VkdErrorType
from vkd_train.bags import dataset
from vkd_train.bags import schema as bf
from vkd_train.cli.main import main
from vkd_train.learn import video

ROOT = Path(__file__).resolve().parents[1]
VKD = str(Path(sys.executable).parent / "vkd")
SAMPLE = ROOT / "bags" / "samples" / "acrobot_seed0_3ep"
TEACHER = ROOT / "models" / "teachers" / "cartpole_seed0.pt"
ACROBOT_TEACHER = ROOT / "models" / "teachers" / "acrobot_seed0.pt"
ANGLE = ROOT / "models" / "heads" / "cartpole_seed0_angle.pt"
OFF = 48  # a grey value off by more than this is a wrong pixel, not codec loss
TRUE_MAX = 10  # at most this many wrong pixels in a true frame (measured: 0 or 1)


def decode(path: Path) -> np.ndarray:
    import cv2

    cap = cv2.VideoCapture(str(path))
    assert cap.isOpened(), path
    frames = []
    while True:
        ok, frame = cap.read()
        if not ok:
            break
        frames.append(frame[:, :, ::-1])  # BGR -> RGB
    cap.release()
    return np.stack(frames)


def wrong(decoded: np.ndarray, reference: np.ndarray) -> int:
    """Pixels of RGB ``decoded`` whose grey value is off from ``reference``'s by more than OFF."""
    import cv2

    def grey(rgb):
        return cv2.cvtColor(np.ascontiguousarray(rgb, dtype=np.uint8), cv2.COLOR_RGB2GRAY).astype(np.int16)

    return int((np.abs(grey(decoded) - grey(reference)) > OFF).sum())


def crop(img: np.ndarray, box) -> np.ndarray:
    y0, y1, x0, x1 = box
    return img[y0:y1, x0:x1]


# ----------------------------------------------------------------------------- pure drawing
def test_compose_frame_puts_the_full_frame_left_the_policy_input_right_and_the_text_below():
    rng = np.random.default_rng(0)
    full = rng.integers(0, 256, (400, 600, 3), dtype=np.uint8)
    obs = rng.integers(0, 256, (4, 84, 84), dtype=np.uint8)
    frame = video.compose_frame(full, obs, 7, 1, [0.5, -0.25], episode=2, ret=7.0, action_names=("l", "r"))
    regions = video.layout(400, 600)
    assert frame.shape == (400 + video.BAND_H, 1000, 3) and frame.dtype == np.uint8
    assert np.array_equal(crop(frame, regions["full"]), full)
    panel = crop(frame, regions["input"])
    assert np.array_equal(panel, video.input_panel(obs, 400))
    for k, box in enumerate(video.input_cells(400)):  # oldest first, each frame upscaled x2
        assert np.array_equal(crop(panel, box), np.repeat(video.upscale(obs[k], 2)[:, :, None], 3, axis=2)), k
    # a grey full frame is drawn as grey RGB
    grey = video.compose_frame(full[:, :, 0], obs, 7, 1, [0.5, -0.25])
    assert np.array_equal(crop(grey, regions["full"]), np.repeat(full[:, :, :1], 3, axis=2))


def _changed(a: np.ndarray, b: np.ndarray, regions: dict) -> set[str]:
    return {name for name in ("full", "input", "step", "action", "logits", "info")
            if not np.array_equal(crop(a, regions[name]), crop(b, regions[name]))}


def test_each_caption_line_shows_its_own_value():
    full = np.full((400, 600, 3), 255, np.uint8)
    obs = np.zeros((4, 84, 84), np.uint8)
    regions = video.layout(400, 600)
    base = dict(episode=0, ret=3.0, action_names=("push left", "push right"))
    a = video.compose_frame(full, obs, 3, 0, [1.0, 0.0], **base)
    assert _changed(a, video.compose_frame(full, obs, 4, 0, [1.0, 0.0], **base), regions) == {"step"}
    # another action with the same logits: the action line, and the logits line's highlight
    assert _changed(a, video.compose_frame(full, obs, 3, 1, [1.0, 0.0], **base), regions) == {"action", "logits"}
    assert _changed(a, video.compose_frame(full, obs, 3, 0, [2.0, 0.0], **base), regions) == {"logits"}
    assert _changed(a, video.compose_frame(full, obs, 3, 0, [1.0, 0.0], **{**base, "ret": 4.0}), regions) == {"info"}


def _line(text: str, width: int, color) -> np.ndarray:
    """A caption line drawn here, independently of compose_frame: the text at x 10 on the background."""
    import cv2

    img = np.empty((video.LINE_H, width, 3), np.uint8)
    img[:] = video.BACKGROUND
    cv2.putText(img, text, (10, 19), cv2.FONT_HERSHEY_SIMPLEX, video.FONT_SCALE, color, 1, cv2.LINE_AA)
    return img


def test_the_caption_says_the_step_and_action_it_is_given():
    full = np.full((400, 600, 3), 255, np.uint8)
    frame = video.compose_frame(full, np.zeros((4, 84, 84), np.uint8), 17, 1, [0.25, 0.75], episode=2, seed=9,
                                ret=17.0, action_names=action_names("cartpole"))
    regions = video.layout(400, 600)
    assert np.array_equal(crop(frame, regions["step"]), _line("episode 2   step 17   (seed 9)", 1000, video.INK))
    assert np.array_equal(crop(frame, regions["action"]), _line("action 1: push right", 1000, video.CHOSEN))
    assert not np.array_equal(crop(frame, regions["step"]), _line("episode 2   step 18   (seed 9)", 1000, video.INK))


# ----------------------------------------------------------------------------- vkd video
def _expected_policy_frames(policy_path: Path, env: str, episodes: int, seed: int, max_steps: int):
    """The frames a policy video must hold, built from trace()'s steps and an env of our own."""
    from vkd_env.envs import PixelEnv
    from vkd_policy import load_policy
    from vkd_train.learn.evaluation import trace

    steps = trace(load_policy(policy_path), env, episodes, seed=seed)
    pixel_env = PixelEnv(env, renderer="fast", render_mode="rgb_array")
    fulls, frames, kept = [], [], []
    for episode in range(episodes):
        obs, _ = pixel_env.reset(seed=seed + episode)
        ret = 0.0
        for s in [s for s in steps if s["episode"] == episode][:max_steps]:
            full = pixel_env.render().copy()
            fulls.append(full)
            kept.append(s)
            frames.append(video.compose_frame(full, obs, s["t"], s["action"], s["logits"], episode=episode,
                                              seed=seed + episode, ret=ret, action_names=action_names(env),
                                              note=f"left: the env's {full.shape[1]}x{full.shape[0]} render"))
            obs, reward, *_ = pixel_env.step(s["action"])
            ret += reward
    return kept, fulls, frames


@pytest.mark.slow
def test_vkd_video_holds_every_step_with_the_envs_full_frame_and_the_policys_actions(tmp_path, capsys):
    out = tmp_path / "ep.mp4"
    assert main(["video", "--policy", str(ACROBOT_TEACHER), "--env", "acrobot", "--episodes", "2", "--max-steps", "40",
                 "--seed", "5", "--out", str(out)]) == 0
    assert "2 episodes" in capsys.readouterr().out
    frames = decode(out)
    steps, fulls, expected = _expected_policy_frames(ACROBOT_TEACHER, "acrobot", 2, 5, 40)
    assert len(frames) == len(steps) == 80  # one frame per step: 2 episodes cut at 40 steps
    assert frames.shape[1:] == (500 + video.BAND_H, 1000, 3)
    regions = video.layout(500, 500)
    for k, (got, full, want) in enumerate(zip(frames, fulls, expected)):
        left = crop(got, regions["full"])
        assert wrong(left, full) <= TRUE_MAX, k  # the env's own full frame, up to codec loss
        assert wrong(got, want) <= TRUE_MAX, k  # and the whole frame is the one for this step
    # the metric sees a frame off by one pixel, a transposed one, and one step early or late
    left = crop(frames[10], regions["full"])
    assert wrong(left, np.roll(fulls[10], 1, axis=1)) > 200 and wrong(left, np.roll(fulls[10], 1, axis=0)) > 200
    assert wrong(left, np.ascontiguousarray(fulls[10].transpose(1, 0, 2))) > 200
    for k in (10, 25, 50):
        for other in (k - 1, k + 1):
            assert wrong(crop(frames[k], regions["step"]), crop(expected[other], regions["step"])) > 2 * TRUE_MAX
    # the policy acts on what it sees: two actions occur, and their caption lines differ
    actions = [s["action"] for s in steps]
    assert len(set(actions)) >= 2
    k0, k1 = actions.index(actions[0]), next(k for k, a in enumerate(actions) if a != actions[0])
    assert wrong(crop(frames[k0], regions["action"]), crop(frames[k1], regions["action"])) > 2 * TRUE_MAX


@pytest.mark.slow
def test_the_same_seed_gives_the_same_video_and_another_seed_another(tmp_path):
    from vkd_policy import load_policy

    policy = load_policy(ANGLE)
    runs = {}
    for name, seed in (("a", 3), ("b", 3), ("c", 4)):
        out = tmp_path / f"{name}.mp4"
        r = video.policy_video(policy, "cartpole", 2, out, seed=seed, max_steps=15)
        runs[name] = (r["steps"], decode(out))
        assert r["frames"] == len(runs[name][1]) == 30 and r["codec"] == "mp4v"
    assert runs["a"][0] == runs["b"][0] and np.array_equal(runs["a"][1], runs["b"][1])
    assert not np.array_equal(runs["a"][1], runs["c"][1])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.mp4", "b.mp4", "c.mp4"]  # no partial files left


@pytest.mark.slow
def test_the_angle_head_video_shows_the_actions_vkd_evaluate_takes(tmp_path):
    """A head is composed with the teacher it names; its video plays trace()'s (= evaluate's) actions
    over gymnasium's 600x400 CartPole render."""
    out = tmp_path / "angle.mp4"
    r = video.policy_video(video.load_checked(str(ANGLE), "cartpole"), "cartpole", 1, out, seed=0, max_steps=12)
    reference, fulls, expected = _expected_policy_frames(ANGLE, "cartpole", 1, 0, 12)
    assert [s["action"] for s in r["steps"]] == [s["action"] for s in reference]
    np.testing.assert_allclose([s["logits"] for s in r["steps"]], [s["logits"] for s in reference], rtol=1e-6)
    frames = decode(out)
    assert frames.shape == (12, 400 + video.BAND_H, 1000, 3)
    regions = video.layout(400, 600)
    for k, (got, full, want) in enumerate(zip(frames, fulls, expected)):
        assert wrong(crop(got, regions["full"]), full) <= TRUE_MAX and wrong(got, want) <= TRUE_MAX, k
    assert wrong(crop(frames[5], regions["full"]), np.roll(fulls[5], 1, axis=0)) > 200


# ----------------------------------------------------------------------------- vkd bag video
def _expected_bag_frames(bag: Path, episode: int, frame_topic: bool):
    arrays = dataset.read_bag(bag)
    _, observations = dataset.read_observations(bag)
    rows = np.flatnonzero(arrays.transitions[:, 3] == episode)
    rows = rows[np.argsort(arrays.transitions[rows, 4])]
    source = (f"left: {bf.FRAME} (84x84 mono8) x5" if frame_topic else
              f"left: the observation's newest frame x5 (no {bf.FRAME} in this bag)")
    ret, out = 0.0, []
    for row in rows:
        out.append(video.compose_frame(video.upscale(observations[row][-1], 5), observations[row],
                                       int(arrays.transitions[row, 4]), int(arrays.actions[row]), arrays.logits[row],
                                       episode=episode, ret=ret, action_names=action_names("acrobot"),
                                       note=source + "; teacher's action"))
        ret += float(arrays.transitions[row, 0])
    return rows, observations, out


@pytest.mark.slow
def test_bag_video_of_the_committed_sample_shows_the_upscaled_observation_frame(tmp_path, capsys):
    out = tmp_path / "sample.mp4"
    assert video.read_frames(SAMPLE) is None  # recorded before /vkd/frame existed
    assert main(["bag", "video", str(SAMPLE), "--episode", "1", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "episode 1" in printed and "64 frames 840x532 at 15 fps (mp4v)" in printed and "no /vkd/frame" in printed
    frames = decode(out)
    rows, observations, expected = _expected_bag_frames(SAMPLE, 1, frame_topic=False)
    assert len(frames) == len(rows) == 64 and frames.shape[1:] == (420 + video.BAND_H, 840, 3)
    regions = video.layout(420, 420)
    for k, (got, want) in enumerate(zip(frames, expected)):
        assert wrong(got, want) <= TRUE_MAX, k
    newest = np.repeat(video.upscale(observations[rows[20]][-1], 5)[:, :, None], 3, axis=2)
    assert wrong(crop(frames[20], regions["full"]), np.roll(newest, 5, axis=1)) > 200  # the metric sees a shift
    oldest = np.repeat(video.upscale(observations[rows[20]][0], 5)[:, :, None], 3, axis=2)
    assert wrong(crop(frames[20], regions["full"]), oldest) > 200  # the newest frame, not the oldest


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    out = tmp_path_factory.mktemp("bags") / "rec"
    done = subprocess.run([VKD, "record", "--teacher", str(ACROBOT_TEACHER), "--env", "acrobot", "--episodes", "2",
                           "--seed", "0", "--out", str(out)], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stdout + done.stderr
    return out


@pytest.mark.ros
@pytest.mark.slow
def test_a_recorded_bag_holds_the_newest_frame_as_mono8_for_every_step(recorded):
    meta = yaml.safe_load((recorded / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    counts = {t["topic_metadata"]["name"]: t["message_count"] for t in meta["topics_with_message_count"]}
    types = {t["topic_metadata"]["name"]: t["topic_metadata"]["type"] for t in meta["topics_with_message_count"]}
    data = dataset.load(recorded)
    assert counts[bf.FRAME] == counts[bf.OBS] == len(data) and types[bf.FRAME] == "sensor_msgs/msg/Image"
    stamps, frames = video.read_frames(recorded)
    obs_stamps, observations = dataset.read_observations(recorded)
    assert np.array_equal(stamps, obs_stamps)  # under each step's stamp
    assert np.array_equal(frames, observations[:, -1])  # the newest frame of the step's observation
    # what a viewer decodes (mcap-ros2, as Foxglove reads it): 84x84 mono8, stamped like the observation
    from mcap_ros2.reader import read_ros2_messages

    msgs = list(read_ros2_messages(str(next(recorded.glob("*.mcap"))), topics=[bf.FRAME]))
    assert len(msgs) == len(data)
    m = msgs[0]
    assert (m.ros_msg.encoding, m.ros_msg.height, m.ros_msg.width, m.ros_msg.step) == ("mono8", 84, 84, 84)
    assert m.ros_msg.header.stamp.sec * 10**9 + m.ros_msg.header.stamp.nanosec == m.log_time_ns
    assert m.ros_msg.header.frame_id.startswith("vkd/acrobot/")
    # frames travel in the image chunks, which feature-level reads never decompress
    from mcap.reader import make_reader

    with open(next(recorded.glob("*.mcap")), "rb") as f:
        summary = make_reader(f).get_summary()
    topic = {cid: ch.topic for cid, ch in summary.channels.items()}
    chunks = [{topic[cid] for cid in ci.message_index_offsets} for ci in summary.chunk_indexes]
    assert any(bf.FRAME in c for c in chunks) and all(c <= {bf.OBS, bf.FRAME} for c in chunks if bf.FRAME in c)
    # the readers of KD arrays are unaffected and agree
    fast, slow = dataset.read_bag(recorded, "fast"), dataset.read_bag(recorded, "rosbags")
    for name in ("stamps", "features", "logits", "actions", "transitions"):
        np.testing.assert_array_equal(getattr(fast, name), getattr(slow, name))
    info = subprocess.run([VKD, "bag", "info", str(recorded)], capture_output=True, text=True, timeout=120)
    assert info.returncode == 0 and f"{bf.FRAME}" in info.stdout, info.stdout + info.stderr


@pytest.mark.ros
@pytest.mark.slow
def test_bag_video_of_a_recorded_bag_shows_its_frame_topic(recorded, tmp_path):
    out = tmp_path / "rec.mp4"
    r = video.bag_video(recorded, 1, out)
    assert r["frame_topic"] is True
    frames = decode(out)
    rows, _, expected = _expected_bag_frames(recorded, 1, frame_topic=True)
    assert len(frames) == len(rows) == r["frames"]
    for k, (got, want) in enumerate(zip(frames, expected)):
        assert wrong(got, want) <= TRUE_MAX, k


# ----------------------------------------------------------------------------- bad input
def _vkd(*args: str, env: dict | None = None) -> subprocess.CompletedProcess:
    import os

    return subprocess.run([VKD, *args], capture_output=True, text=True, timeout=180, env={**os.environ, **(env or {})})


def _refused(done: subprocess.CompletedProcess, *needles: str) -> None:
    assert done.returncode == 2, done.stdout + done.stderr
    assert "Traceback" not in done.stderr, done.stderr
    for needle in needles:
        assert needle in done.stderr, (needle, done.stderr)


@pytest.mark.slow
def test_a_head_without_its_teacher_and_a_policy_for_another_env_are_refused_by_name(tmp_path):
    home = tmp_path / "home"  # a checkout without models/teachers/
    home.mkdir()
    head = tmp_path / "angle.pt"
    shutil.copy(ANGLE, head)
    out = tmp_path / "x.mp4"
    _refused(_vkd("video", "--policy", str(head), "--env", "cartpole", "--out", str(out), env={"VKD_HOME": str(home)}),
             "'angle' head; its teacher models/teachers/cartpole_seed0.pt", "does not exist", "--teacher")
    _refused(_vkd("video", "--policy", str(ANGLE), "--env", "acrobot", "--out", str(out)),
             "is a policy for vkd/CartPolePixels-v0, not vkd/AcrobotPixels-v0", "--env cartpole")
    _refused(_vkd("video", "--policy", str(ANGLE), "--env", "cartpole", "--teacher", str(tmp_path / "no.pt"),
                  "--out", str(out)), "--teacher", "does not exist")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["angle.pt", "home"]  # no video, no partial file


def test_bad_episodes_out_and_bags_are_refused_by_name(tmp_path, capsys):
    not_a_folder = tmp_path / "file"
    not_a_folder.write_text("")
    cases = [
        (["video", "--policy", str(TEACHER), "--env", "cartpole", "--out", str(not_a_folder / "x.mp4")],
         "cannot write --out"),
        (["video", "--policy", str(TEACHER), "--env", "cartpole", "--out", str(tmp_path / "no" / "x.mp4")],
         "cannot write --out"),
        (["video", "--policy", str(TEACHER), "--env", "cartpole", "--out", str(tmp_path / "x.gif")],
         ".gif is not a video type"),
        (["video", "--policy", str(TEACHER), "--env", "cartpole", "--out", str(tmp_path)], "is a folder"),
        (["bag", "video", str(SAMPLE), "--episode", "7", "--out", str(tmp_path / "x.mp4")],
         "has no episode 7: its 3 episodes are 0..2"),
        (["bag", "video", str(tmp_path / "nobag"), "--out", str(tmp_path / "x.mp4")], "does not exist"),
        (["bag", "video", str(SAMPLE), "--out", str(not_a_folder / "x.mp4")], "cannot write --out"),
    ]
    for argv, needle in cases:
        assert main(argv) == 2, argv
        err = capsys.readouterr().err
        assert needle in err and "fix:" in err, (argv, err)
    for argv in (["video", "--policy", str(TEACHER), "--env", "cartpole", "--episodes", "0", "--out", "x.mp4"],
                 ["video", "--policy", str(TEACHER), "--env", "cartpole", "--episodes", "-1", "--out", "x.mp4"],
                 ["video", "--policy", str(TEACHER), "--env", "cartpole", "--fps", "0", "--out", "x.mp4"],
                 ["bag", "video", str(SAMPLE), "--episode", "-1", "--out", "x.mp4"]):
        with pytest.raises(SystemExit) as stop:
            main(argv)
        assert stop.value.code == 2
        assert "error: argument" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file"]  # nothing written, no partial file
    with pytest.raises(VkdErrorType, match="--episodes 0"):
        video.policy_video(None, "cartpole", 0, tmp_path / "y.mp4")


def test_bad_episodes_on_the_command_line_print_no_traceback(tmp_path):
    done = _vkd("video", "--policy", str(TEACHER), "--env", "cartpole", "--episodes", "0", "--out", str(tmp_path / "x.mp4"))
    assert done.returncode == 2 and "--episodes: 0 must be at least 1" in done.stderr and "Traceback" not in done.stderr
    done = _vkd("bag", "video", str(SAMPLE), "--episode", "9", "--out", str(tmp_path / "x.mp4"))
    _refused(done, "has no episode 9")


# ----------------------------------------------------------------------------- codecs
class _OpenCV:
    """cv2 as on a machine whose OpenCV cannot encode some fourccs."""

    def __init__(self, refuse: set[str]) -> None:
        import cv2

        self.cv2, self.refuse = cv2, {cv2.VideoWriter_fourcc(*c) for c in refuse}

    def __getattr__(self, name):
        return getattr(self.cv2, name)

    def VideoWriter(self, path, fourcc, fps, size):  # noqa: N802 - OpenCV's name
        if fourcc in self.refuse:
            return _Closed()
        return self.cv2.VideoWriter(path, self.cv2.VideoWriter_fourcc(*"mp4v"), fps, size)


class _Closed:
    def isOpened(self):  # noqa: N802
        return False

    def release(self):
        pass


def test_the_codec_falls_back_with_a_note_and_refuses_by_name_when_none_works(tmp_path, monkeypatch, capsys):
    frame = video.compose_frame(np.full((420, 420), 200, np.uint8), np.zeros((4, 84, 84), np.uint8), 0, 0, [0.0, 1.0])
    with pytest.raises(ValueError, match="too small"):
        video.compose_frame(np.full((84, 84), 200, np.uint8), np.zeros((4, 84, 84), np.uint8), 0, 0, [0.0, 1.0])
    monkeypatch.setattr(video, "_cv2", lambda: _OpenCV({"mp4v"}))
    with video.VideoFile(tmp_path / "a.mp4", 10) as out:
        out.write(frame)
        out.write(frame)
    assert out.codec == "avc1" and "cannot write fourcc mp4v; writing avc1 instead" in capsys.readouterr().err
    assert len(decode(tmp_path / "a.mp4")) == 2
    monkeypatch.setattr(video, "_cv2", lambda: _OpenCV({"mp4v", "avc1"}))
    with pytest.raises(VkdErrorType, match=r"cannot write \.mp4 video here \(tried fourcc mp4v, avc1\)") as error:
        with video.VideoFile(tmp_path / "b.mp4", 10) as out:
            out.write(frame)
    assert ".avi" in str(error.value)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.mp4"]  # the failed one left nothing behind


# ----------------------------------------------------------------------------- the frame reader on damaged bags
def test_the_frame_reader_fails_only_with_vkd_errors_on_mutated_bags(tmp_path):
    """read_frames reads untrusted files: mutated copies of a small bag with /vkd/frame (written by the
    recorder's own writer) give frames or a VkdError naming the problem, never another exception."""
    from test_fuzz_bags import _mutate

    from vkd_train.bags.writer import KDBagWriter
    from vkd_train.nodes.recorder import _with_frames

    ts = bf.typestore()
    base = tmp_path / "base"
    w = _with_frames(KDBagWriter)(base, {"fuzz": True}, block_steps=4, compression="none")
    for k in range(10):
        stamp = 1_000 + k
        obs = np.full((4, 84, 84), k, np.uint8)
        obs[-1, k] = 200  # the newest frame differs from the others
        img = ts.types["sensor_msgs/msg/Image"](header=bf._header(ts, stamp, f"vkd/fuzz/0/{k}"), height=84, width=84,
                                                encoding="8UC4", is_bigendian=0, step=336,
                                                data=np.ascontiguousarray(obs.transpose(1, 2, 0)).reshape(-1))
        w.add_step(stamp, bytes(ts.serialize_cdr(img, bf.TYPES[bf.OBS])), bf.encode_features(np.zeros(512, np.float32)),
                   bf.encode_action(stamp, np.array([0.5, -0.5], np.float32), 0),
                   bf.encode_transition(stamp, [1.0, float(k == 9), 0.0, 0, k]), frame=bf.encode_frame(stamp, obs[-1]))
    w.close()
    stamps, frames = video.read_frames(base)
    _, observations = dataset.read_observations(base)
    assert np.array_equal(stamps, 1_000 + np.arange(10)) and np.array_equal(frames, observations[:, -1])
    mcap = next(base.glob("*.mcap"))
    original = mcap.read_bytes()
    rng = np.random.default_rng(7)
    outcomes = {}
    for k in range(150):
        bag = tmp_path / f"m{k}"
        shutil.copytree(base, bag)
        (bag / mcap.name).write_bytes(_mutate(original, rng))
        try:
            video.read_frames(bag)
            outcome = "ok"
        except VkdErrorType:
            outcome = "VkdError"
        outcomes[outcome] = outcomes.get(outcome, 0) + 1
        shutil.rmtree(bag)
    assert set(outcomes) == {"ok", "VkdError"}, outcomes  # anything else raised out of the loop above


# ----------------------------------------------------------------------------- the Foxglove layout
def test_the_foxglove_layout_shows_the_frame_topic_and_plots_fields_a_kd_bag_has():
    """Not a test in Foxglove itself (not installable here): the layout is well-formed, every panel of
    the split tree is configured, and every message path names a topic and field of a KD bag."""
    import json
    import re

    layout = json.loads((ROOT / "docs" / "foxglove" / "vkd_bag_layout.json").read_text())
    panels = set(layout["configById"])

    def leaves(node):
        return {node} if isinstance(node, str) else leaves(node["first"]) | leaves(node["second"])

    assert leaves(layout["layout"]) == panels
    images = [c for k, c in layout["configById"].items() if k.startswith("Image!")]
    assert [c["imageMode"]["imageTopic"] for c in images] == [bf.FRAME]
    fields = {bf.ACTION: ("axes", "buttons"), bf.TRANSITION: ("position",), bf.EPISODE: ("status",)}
    paths = [p["value"] for k, c in layout["configById"].items() if k.startswith("Plot!") for p in c["paths"]]
    paths += [c["topicPath"] for k, c in layout["configById"].items() if k.startswith("RawMessages!")]
    assert {"/vkd/action.axes[0]", "/vkd/action.buttons[0]", "/vkd/transition.position[0]"} <= set(paths)
    for path in paths:
        topic, field = re.match(r"(/vkd/\w+)\.(\w+)", path).groups()
        assert field in fields[topic], path
    # position[0] is the reward, the first of the transition's names
    assert bf.TRANSITION_FIELDS[0] == "reward"
