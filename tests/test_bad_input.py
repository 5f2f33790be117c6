"""Bad input found by a hostile review: each is refused by name, never a traceback, a bomb or data loss."""
from __future__ import annotations

import json
import os
import shutil
import struct
import subprocess
import sys
import zipfile
import zlib
from pathlib import Path

import numpy as np
import pytest
import torch
import zstandard

from vkd_env.errors import VkdError
from vkd_train.bags import dataset
from vkd_train.bags import repair as bag_repair

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "bags" / "samples" / "acrobot_seed0_3ep"
VKD = str(Path(sys.executable).parent / "vkd")


def _copy_sample(tmp_path: Path) -> Path:
    bag = tmp_path / "b"
    shutil.copytree(SAMPLE, bag)
    return bag


def test_many_small_chunks_that_declare_large_sizes_are_refused_as_a_bomb(tmp_path):
    """Each chunk is within the per-chunk ceiling; together they would inflate ~600x the file."""
    bag = _copy_sample(tmp_path)
    mcap = next(bag.glob("*.mcap"))
    with open(mcap, "rb") as f:
        cut = bag_repair.scan(f, mcap).cut  # the end of the last complete chunk
    usize = 32 * 1024 * 1024
    data = struct.pack("<BQ", 0x7F, usize - 9) + bytes(usize - 9)  # one record of an opcode readers skip
    comp = zstandard.ZstdCompressor(level=3).compress(data)
    body = (struct.pack("<QQQI", 0, 0, usize, zlib.crc32(data)) + struct.pack("<I", 4) + b"zstd"
            + struct.pack("<Q", len(comp)) + comp)
    chunk = struct.pack("<BQ", 0x06, len(body)) + body
    mcap.write_bytes(mcap.read_bytes()[:cut] + chunk * 20)
    bag_repair.repair(bag)  # a well-formed file now: summary, indexes, statistics
    for orig in bag.glob("*.orig*"):
        orig.unlink()
    with pytest.raises(dataset.DatasetError, match="decompression bomb"):
        dataset.read_bag(bag)


def test_a_checkpoint_with_a_compressed_member_is_refused_before_inflating(tmp_path):
    plain, bomb = tmp_path / "plain.pt", tmp_path / "bomb.pt"
    meta = json.dumps({"head": "d8", "n_actions": 2, "env_id": "vkd/CartPolePixels-v0", "encoder_sha256": "x",
                       "teacher": "models/teachers/cartpole_seed0.pt"})
    torch.save({"format": "vkd-policy-1", "metadata": meta, "head": {"big": torch.zeros(1 << 22)}}, plain)
    with zipfile.ZipFile(plain) as zi, zipfile.ZipFile(bomb, "w", zipfile.ZIP_DEFLATED) as zo:
        for info in zi.infolist():
            zo.writestr(info.filename, zi.read(info.filename))
    assert bomb.stat().st_size < plain.stat().st_size / 100
    from vkd_policy import checkpoint

    with pytest.raises(VkdError, match="is compressed"):
        checkpoint.load(bomb)


def test_non_finite_logits_in_a_bag_are_refused_naming_the_step(tmp_path):
    from vkd_train.bags import schema as bf
    from vkd_train.bags.writer import KDBagWriter

    w = KDBagWriter(tmp_path / "nan", {"test": True}, block_steps=8)
    for k in range(10):
        logits = np.array([0.1, np.nan if k == 6 else 0.2], np.float32)
        w.small += [(bf.FEATURES, 1000 + k, bf.encode_features(np.full(512, k, np.float32))),
                    (bf.ACTION, 1000 + k, bf.encode_action(1000 + k, logits, 0)),
                    (bf.TRANSITION, 1000 + k, bf.encode_transition(1000 + k, [1.0, 0.0, 0.0, 0, k]))]
        w.images.append((1000 + k, b"\x00" * 8))
    w.close()
    with pytest.raises(dataset.DatasetError, match="logits of the step stamped 1006 are not finite"):
        dataset.load(tmp_path / "nan")


@pytest.mark.parametrize("content", ["", "[1, 2]", "{}", "x: [", "rosbag2_bagfile_information: {version: 9}",
                                     "rosbag2_bagfile_information: {version: 9, storage_identifier: mcap, "
                                     "duration: {nanoseconds: abc}, topics_with_message_count: []}"])
def test_a_damaged_metadata_yaml_is_named_and_repair_rewrites_it(tmp_path, content):
    bag = _copy_sample(tmp_path)
    (bag / "metadata.yaml").write_text(content)
    info = subprocess.run([VKD, "bag", "info", str(bag)], capture_output=True, text=True, timeout=120)
    assert info.returncode == 2 and "metadata.yaml" in info.stderr and "vkd bag repair" in info.stderr
    assert "Traceback" not in info.stderr
    done = subprocess.run([VKD, "bag", "repair", str(bag)], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0 and "metadata.yaml rewritten" in done.stdout, done.stdout + done.stderr
    again = subprocess.run([VKD, "bag", "info", str(bag), "--json"], capture_output=True, text=True, timeout=120)
    assert again.returncode == 0 and json.loads(again.stdout)["steps"] == len(dataset.load(SAMPLE))
    assert (bag / "acrobot_seed0_3ep_0.mcap").read_bytes() == (SAMPLE / "acrobot_seed0_3ep_0.mcap").read_bytes()


def test_a_bag_directory_with_two_mcap_files_is_refused_not_half_read(tmp_path):
    bag = _copy_sample(tmp_path)
    shutil.copy(bag / "acrobot_seed0_3ep_0.mcap", bag / "acrobot_seed0_3ep_1.mcap")
    with pytest.raises(dataset.DatasetError, match="2 .mcap files"):
        dataset.load(bag)
    with pytest.raises(VkdError, match="2 .mcap files"):
        bag_repair.repair(bag)


@pytest.mark.parametrize("args", [
    ["distill", "--bag", str(SAMPLE), "--head", "d8", "--lr", "-1", "--out", "OUT"],
    ["distill", "--bag", str(SAMPLE), "--head", "d8", "--threads", "0", "--out", "OUT"],
    ["distill", "--bag", str(SAMPLE), "--head", "d8", "--out", "AFILE"],
    ["evaluate", "--policy", str(ROOT / "models/teachers/acrobot_seed0.pt"), "--env", "acrobot", "--episodes", "0"],
    ["evaluate", "--policy", str(ROOT / "models/teachers/acrobot_seed0.pt"), "--env", "acrobot", "--seed", "-1"],
    ["bench", "render", "--frames", "0"],
    ["bench", "loop", "--steps", "0", "--heads", "teacher"],
    ["teacher", "--env", "cartpole", "--out", "OUT", "--rounds", "-1"],
    ["record", "--teacher", "x.pt", "--env", "cartpole", "--out", "OUT", "--domain-id", "999"],
    ["sweep", str(ROOT / "configs/paper_main.yaml"), "--jobs", "0"],
    ["bag", "play", str(SAMPLE), "--rate", "nan"],
])
def test_bad_command_line_values_are_usage_errors_not_tracebacks(tmp_path, args):
    (tmp_path / "afile").write_text("")
    args = [str(tmp_path / "out") if a == "OUT" else str(tmp_path / "afile") if a == "AFILE" else a for a in args]
    done = subprocess.run([VKD, *args], capture_output=True, text=True, timeout=120)
    assert done.returncode == 2, done.stdout + done.stderr
    assert "Traceback" not in done.stderr and "error:" in done.stderr
    assert not (tmp_path / "out").exists()  # nothing started


CLAIM = "from vkd_train.launch.processes import private_domain; import sys, time; print(private_domain(), flush=True); time.sleep(5)"


def test_loops_started_at_once_claim_different_private_domains_never_the_shell_s():
    env = dict(os.environ, ROS_DOMAIN_ID="51")
    procs = [subprocess.Popen([sys.executable, "-c", CLAIM], env=env, stdout=subprocess.PIPE, text=True)
             for _ in range(4)]
    try:
        domains = [int(p.stdout.readline()) for p in procs]
    finally:
        for p in procs:
            p.kill()
            p.wait()
    assert len(set(domains)) == 4 and all(52 <= d <= 100 for d in domains), domains
