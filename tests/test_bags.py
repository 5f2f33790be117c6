"""KD bags: recording over real ROS 2 processes, signals, repair, write errors, readers, alignment."""
from __future__ import annotations

import json
import os
import resource
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from models import make_models
from steptrace import assert_same_steps
from vkd_env.errors import VkdError
from vkd_train.bags import schema as bf
from vkd_train.bags import dataset
from vkd_train.bags.writer import KDBagWriter

BIN = Path(sys.executable).parent
VKD, ROS2 = str(BIN / "vkd"), str(BIN / "ros2")


@pytest.fixture(scope="module")
def teacher(tmp_path_factory):
    home = make_models(tmp_path_factory.mktemp("home"))
    return home / "models/teachers/cartpole_seed0.pt"


@pytest.fixture(scope="module")
def recorded(teacher, tmp_path_factory):
    out = tmp_path_factory.mktemp("bags") / "rec"
    # in a namespace: the nodes talk on /rec/vkd/..., the bag holds the root names (/vkd/observation, ...)
    done = subprocess.run([VKD, "record", "--teacher", str(teacher), "--env", "cartpole", "--episodes", "4",
                           "--out", str(out), "--seed", "3", "--namespace", "/rec"], capture_output=True, text=True,
                          timeout=180)
    assert done.returncode == 0, done.stdout + done.stderr
    return out


@pytest.mark.ros
@pytest.mark.slow
def test_recorded_bag_is_rosbag2_v9_mcap_with_provenance_and_teacher_returns(recorded, teacher):
    meta = yaml.safe_load((recorded / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert meta["version"] == 9 and meta["storage_identifier"] == "mcap"
    topics = {t["topic_metadata"]["name"]: t for t in meta["topics_with_message_count"]}
    assert set(topics) == set(bf.TYPES)
    for t in topics.values():
        assert isinstance(t["topic_metadata"]["offered_qos_profiles"], list)
        assert t["topic_metadata"]["type_description_hash"].startswith("RIHS01_")
    prov = meta["custom_data"]
    assert prov["env_id"] == "vkd/CartPolePixels-v0" and len(prov["teacher_sha256"]) == 64
    for key in ("renderer", "seed", "vkd_version", "git_commit", "packages", "command"):
        assert key in prov
    data = dataset.load(recorded)
    assert data.n_episodes == 4 and topics[bf.FEATURES]["message_count"] == len(data)
    # every recorded step is the teacher's own greedy step of episodes seeded 3, 4, 5, 6: the same
    # observation, logits, action and reward as stepping the env in process (the teacher uses both actions)
    from vkd_policy import load_policy
    from vkd_train.learn.evaluation import trace

    policy = load_policy(teacher)
    # a bag holds every observation: none may be missing
    assert_same_steps(bag_steps(recorded), trace(policy, "cartpole", 4, seed=3), what="recorded", min_seen=1.0)
    # features and logits are the teacher's on the recorded observations
    from rosbags.highlevel import AnyReader

    with AnyReader([recorded], default_typestore=bf.typestore()) as r:
        conn = [c for c in r.connections if c.topic == bf.OBS]
        obs = [r.deserialize(raw, c.msgtype) for c, _, raw in r.messages(connections=conn)][:5]
    frames = np.stack([np.frombuffer(bytes(m.data), np.uint8).reshape(84, 84, 4).transpose(2, 0, 1) for m in obs])
    np.testing.assert_allclose(policy.features(frames).numpy(), data.features[:5], rtol=1e-5, atol=1e-5)


@pytest.mark.ros
@pytest.mark.slow
def test_both_readers_and_both_libraries_agree(recorded):
    fast, slow = dataset.read_bag(recorded, "fast"), dataset.read_bag(recorded, "rosbags")
    for name in ("stamps", "features", "logits", "actions", "transitions"):
        np.testing.assert_array_equal(getattr(fast, name), getattr(slow, name))
    from mcap_ros2.reader import read_ros2_messages

    counts = {}
    for m in read_ros2_messages(str(next(recorded.glob("*.mcap")))):
        counts[m.channel.topic] = counts.get(m.channel.topic, 0) + 1
    assert counts[bf.OBS] == counts[bf.FEATURES] == len(fast.stamps)


@pytest.mark.ros
@pytest.mark.slow
def test_an_existing_bag_path_is_never_overwritten(recorded, teacher):
    before = sorted((p.name, p.stat().st_size) for p in recorded.iterdir())
    done = subprocess.run([VKD, "record", "--teacher", str(teacher), "--env", "cartpole", "--episodes", "1",
                           "--out", str(recorded)], capture_output=True, text=True, timeout=60)
    assert done.returncode == 2 and "already exists" in done.stderr and "Traceback" not in done.stderr
    assert sorted((p.name, p.stat().st_size) for p in recorded.iterdir()) == before


def bag_steps(bag: Path) -> list[dict]:
    """The steps a KD bag recorded, shaped like :func:`vkd_train.learn.evaluation.trace`'s."""
    from vkd_train.learn.evaluation import observation_sha256

    stamps, frames = dataset.read_observations(bag)
    arrays = dataset.read_bag(bag)
    assert np.array_equal(stamps, arrays.stamps)
    return [{"episode": int(tr[3]), "t": int(tr[4]), "obs_sha256": observation_sha256(f), "logits": list(z),
             "action": int(a), "reward": float(tr[0])}
            for f, z, a, tr in zip(frames, arrays.logits, arrays.actions, arrays.transitions)]


def _start_pair(procs, teacher, out, episodes, **popen):
    env = dict(os.environ)  # this test run's own domain (conftest)
    rec = procs.start([ROS2, "run", "vkd_train", "recorder", "--ros-args", "-p", f"teacher:={teacher}",
                       "-p", f"out:={out}", "-p", f"episodes:={episodes}"], env=env, **popen)
    node = procs.start([ROS2, "run", "vkd_env", "env_node", "--ros-args", "-p", "env:=cartpole",
                        "-p", f"episodes:={episodes}"], env=env)
    return rec, node


def _wait_steps(out: Path, minimum_bytes: int, timeout: float = 60):
    end = time.monotonic() + timeout
    f = out / f"{out.name}_0.mcap"
    while time.monotonic() < end:
        if f.is_file() and f.stat().st_size >= minimum_bytes:
            return
        time.sleep(0.1)
    raise AssertionError("the recording did not progress")


@pytest.mark.ros
@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_signals_mid_episode_leave_a_closed_readable_bag(procs, teacher, tmp_path, sig):
    out = tmp_path / "sig"
    rec, _ = _start_pair(procs, teacher, out, 200)
    _wait_steps(out, 200_000)
    for _ in range(30):  # an impatient user: the signals keep coming while the bag is being closed
        rec.send_signal(sig)
        time.sleep(0.005)
    log = procs.output(rec, timeout=30)
    assert rec.returncode == 0, log
    assert (out / "metadata.yaml").is_file()
    data = dataset.load(out)
    assert len(data) > 64
    meta = yaml.safe_load((out / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    counts = {t["topic_metadata"]["name"]: t["message_count"] for t in meta["topics_with_message_count"]}
    assert counts[bf.OBS] == counts[bf.FEATURES] == counts[bf.TRANSITION] == len(data)  # only completed steps


@pytest.mark.ros
@pytest.mark.slow
@pytest.mark.parametrize("how", ["Ctrl-C burst to the group", "SIGTERM to vkd record alone"])
def test_ctrl_c_on_vkd_record_closes_the_bag_without_a_traceback(procs, teacher, tmp_path, how):
    """A terminal's Ctrl-C reaches the whole group, and users press it repeatedly; a service manager's SIGTERM
    reaches vkd record alone, which then stops both nodes itself. Either way: the bag closed with every
    completed step, exit 130, no traceback, and no node left running."""
    import psutil

    from conftest import wait_for

    out = tmp_path / "ctrl_c"
    rec = procs.start([VKD, "record", "--teacher", str(teacher), "--env", "cartpole", "--episodes", "200",
                       "--out", str(out), "--seed", "1"])
    _wait_steps(out, 200_000)
    nodes = psutil.Process(rec.pid).children(recursive=True)  # both `ros2 run`s and the nodes they started
    assert len(nodes) >= 2, nodes
    if how.startswith("Ctrl-C"):
        for _ in range(20):  # every Ctrl-C goes to the whole foreground group
            os.killpg(rec.pid, signal.SIGINT)
            time.sleep(0.005)
    else:
        rec.send_signal(signal.SIGTERM)
    log = procs.output(rec, timeout=60)
    assert rec.returncode == 130 and "was closed with every completed step" in log, log
    for bad in ("Traceback", "KeyboardInterrupt"):
        assert bad not in log, log
    wait_for(lambda: not any(p.is_running() and p.status() != psutil.STATUS_ZOMBIE for p in nodes), 30,
             what="the recorder and env_node to end")
    data = dataset.load(out)
    assert len(data) > 64


@pytest.mark.ros
@pytest.mark.slow
def test_sigkill_then_repair_keeps_all_but_the_last_block(procs, teacher, tmp_path):
    out = tmp_path / "kill"
    rec, _ = _start_pair(procs, teacher, out, 200)
    _wait_steps(out, 600_000)
    os.killpg(rec.pid, signal.SIGKILL)
    rec.wait(timeout=10)
    assert not (out / "metadata.yaml").exists()
    with pytest.raises(VkdError, match="bag repair"):
        dataset.load(out)
    done = subprocess.run([VKD, "bag", "repair", str(out)], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0 and "repaired" in done.stdout, done.stdout + done.stderr
    data = dataset.load(out)
    assert len(data) >= 64 and len(data) % 64 == 0  # whole blocks survive, the unfinished one is gone
    from rosbags.highlevel import AnyReader

    with AnyReader([out], default_typestore=bf.typestore()) as r:
        counts = {}
        for conn, _, _ in r.messages():
            counts[conn.topic] = counts.get(conn.topic, 0) + 1
    # every step the reader returns has its features, teacher output and transition (counted per topic: a
    # total would let the frame topic hide a lost block); observations and frames are written together
    assert min(counts.get(t, 0) for t in (bf.FEATURES, bf.ACTION, bf.TRANSITION)) >= len(data), counts
    assert counts.get(bf.OBS, 0) == counts.get(bf.FRAME, 0) > 0, counts
    info = subprocess.run([VKD, "bag", "info", str(out), "--json"], capture_output=True, text=True, timeout=60)
    assert json.loads(info.stdout)["provenance"]["teacher"] == str(teacher)


@pytest.mark.ros
@pytest.mark.slow
def test_a_write_error_stops_the_recording_and_leaves_a_readable_bag(procs, teacher, tmp_path):
    out = tmp_path / "full"
    limit = 400_000  # bytes: the file-size limit makes a write fail like a full disk

    def limit_files():
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

    rec, _ = _start_pair(procs, teacher, out, 500, preexec_fn=limit_files)
    log = procs.output(rec, timeout=120)
    assert rec.returncode == 1, log
    assert "write error" in log and "readable" in log
    data = dataset.load(out)
    assert len(data) >= 64


def _write_bag(path, steps, drop_transition_at=None, wrong_header_at=None):
    w = KDBagWriter(path, {"test": True}, block_steps=8)
    for k in range(steps):
        stamp = 1_000 + k
        header = stamp + 1 if k == wrong_header_at else stamp
        tr = bf.encode_transition(header, [1.0, 0.0, 0.0, k // 5, k % 5])
        if k == drop_transition_at:
            tr = None
        w.small += [(bf.FEATURES, stamp, bf.encode_features(np.full(512, k, np.float32))),
                    (bf.ACTION, stamp, bf.encode_action(header, np.array([0.1, k], np.float32), k % 2))]
        if tr is not None:
            w.small.append((bf.TRANSITION, stamp, tr))
        w.images.append((stamp, b"\x00" * 8))
    w.close()
    return path


def test_misaligned_or_missing_step_parts_fail_loudly(tmp_path):
    good = dataset.load(_write_bag(tmp_path / "good", 20))
    assert len(good) == 20 and good.n_episodes == 4
    with pytest.raises(dataset.DatasetError, match="misaligned"):
        dataset.load(_write_bag(tmp_path / "missing", 20, drop_transition_at=7))
    with pytest.raises(dataset.DatasetError, match="header stamp"):
        dataset.load(_write_bag(tmp_path / "wrong", 20, wrong_header_at=3))
    with pytest.raises(dataset.DatasetError, match="misaligned"):
        dataset.load(_write_bag(tmp_path / "missing2", 20, drop_transition_at=7), reader="rosbags")


def test_budget_takes_whole_episodes_deterministically(tmp_path):
    bag = _write_bag(tmp_path / "b", 50)  # 10 episodes of 5 steps
    a, b = dataset.load(bag, budget=17, seed=1), dataset.load(bag, budget=17, seed=1)
    assert len(a) == 15 and a.n_episodes == 3  # whole episodes only, at most the budget
    np.testing.assert_array_equal(a.features, b.features)
    c = dataset.load(bag, budget=17, seed=2)
    assert not np.array_equal(a.episode_ids, c.episode_ids)
    with pytest.warns(UserWarning):
        assert len(dataset.load(bag, budget=3, seed=0)) == 3  # not one episode fits: the first is cut


ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "bags" / "samples" / "acrobot_seed0_3ep"


def _play(procs, tmp_path, bag, env_name, home, *mode, namespace=None):
    """``vkd bag play BAG`` against a head_node serving the teacher; (stdout, stderr, exit code).
    ``namespace``: both in it (``-r __ns:=`` and ``--namespace``)."""
    env = dict(os.environ, VKD_HOME=str(home))
    ns_head, ns_play = (["-r", f"__ns:={namespace}"], ["--namespace", namespace]) if namespace else ([], [])
    with open(tmp_path / "head_node.log", "w") as log:
        head = procs.start([ROS2, "run", "vkd_policy", "head_node", "--ros-args", *ns_head, "-p", "head:=teacher",
                            "-p", f"env:={env_name}"], env=env, stdout=log)
    done = subprocess.run([VKD, "bag", "play", str(bag), *mode, *ns_play], env=env, capture_output=True, text=True,
                          timeout=300)
    assert head.poll() is None, (tmp_path / "head_node.log").read_text()
    assert "Traceback" not in done.stdout + done.stderr
    return done.stdout, done.stderr, done.returncode


@pytest.mark.ros
@pytest.mark.slow
def test_player_replays_a_recorded_bag_in_lockstep_and_every_answer_is_the_recorded_action(procs, recorded,
                                                                                          teacher, tmp_path):
    out, err, code = _play(procs, tmp_path, recorded, "cartpole", teacher.parents[2], namespace="/replay")
    steps = len(dataset.load(recorded))
    assert code == 0, out + err
    assert f"answered {steps}/{steps} observations (0 published ones unanswered); action agreement with the " \
           f"teacher 1.0000 over the {steps} answered" in out


@pytest.mark.ros
@pytest.mark.slow
@pytest.mark.parametrize("mode", [(), ("--mode", "rate", "--rate", "100")])
def test_player_replays_the_committed_sample_bag_with_its_varying_frame_ids(procs, tmp_path, mode):
    steps = len(dataset.load(SAMPLE))
    assert steps > 100  # episodes past t = 9 and 99: frame ids of three lengths
    out, err, code = _play(procs, tmp_path, SAMPLE, "acrobot", SAMPLE.parents[2], *mode)
    assert code == 0, out + err
    answered = int(out.split("answered ")[1].split("/")[0])
    assert f"/{steps} observations" in out and "action agreement with the teacher 1.0000" in out, out
    if mode:  # rate mode: an unanswered frame is reported and warned about, never silent
        assert answered == steps or ("unanswered" in out and "warning" in err), out + err
    else:
        assert answered == steps, out


def _rosbags_kd_bag(path: Path, steps: int) -> Path:
    """A whole KD bag written by rosbags itself (its MCAP writer, its serialiser), with Image frame ids
    of varying length (hence records of varying size), frames that change every step."""
    from rosbags.rosbag2 import StoragePlugin, Writer

    ts = bf.typestore()
    rng = np.random.default_rng(0)
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        conns = {topic: w.add_connection(topic, bf.TYPES[topic], typestore=ts) for topic in bf.TYPES}
        for k in range(steps):
            stamp = 5_000 + k
            frame = rng.integers(0, 256, (84, 84, 4), dtype=np.uint8)
            image = ts.types["sensor_msgs/msg/Image"](header=bf._header(ts, stamp, "x" * (k % 13)), height=84,
                                                      width=84, encoding="8UC4", is_bigendian=0, step=336,
                                                      data=frame.reshape(-1))
            w.write(conns[bf.OBS], stamp, bytes(ts.serialize_cdr(image, bf.TYPES[bf.OBS])))
            w.write(conns[bf.FEATURES], stamp, bf.encode_features(np.full(512, k, np.float32)))
            w.write(conns[bf.ACTION], stamp, bf.encode_action(stamp, np.array([0.1, 0.2], np.float32), k % 2))
            w.write(conns[bf.TRANSITION], stamp, bf.encode_transition(stamp, [1.0, 0.0, 0.0, k // 10, k % 10]))
    return path


@pytest.mark.ros
@pytest.mark.slow
def test_player_replays_a_kd_bag_written_by_rosbags_with_varying_record_sizes(procs, tmp_path):
    bag = _rosbags_kd_bag(tmp_path / "rosbags_kd", 40)
    assert len(dataset.load(bag)) == 40
    out, err, code = _play(procs, tmp_path, bag, "cartpole", ROOT)
    assert code == 0, out + err
    assert "answered 40/40 observations (0 published ones unanswered)" in out, out


@pytest.mark.slow
def test_agreement_on_the_committed_acrobot_sample_bag():
    out = subprocess.run([VKD, "agreement", "--bag", str(SAMPLE), "--policy",
                          str(SAMPLE.parents[2] / "models/teachers/acrobot_seed0.pt"), "--json"],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    r = json.loads(out.stdout)
    # float32 recomputation of the recorded logits: KL ~1e-9 (1.8e-9 seen under load); an off-by-one
    # pairing of steps gives 1.7e-7, so the bound still tells them apart
    assert r["steps"] == len(dataset.load(SAMPLE)) and r["agreement"] == 1.0 and r["mean_kl"] < 2e-8


@pytest.mark.ros
@pytest.mark.slow
def test_agreement_of_a_student_against_the_recorded_teacher(recorded, teacher):
    out = subprocess.run([VKD, "agreement", "--bag", str(recorded), "--policy", str(teacher), "--json"],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    r = json.loads(out.stdout)
    # the teacher agrees with itself; recomputing in batches moves logits by rounding only (an off-by-one
    # pairing of frames and recorded logits gives a KL of ~1e-4 with this frame-dependent teacher)
    assert r["agreement"] == 1.0 and r["mean_kl"] < 1e-9
    head = teacher.parents[1] / "heads" / "cartpole_seed0_d8.pt"
    r = json.loads(subprocess.run([VKD, "agreement", "--bag", str(recorded), "--policy", str(head), "--teacher",
                                   str(teacher), "--json"], capture_output=True, text=True, timeout=120).stdout)
    assert 0.9 <= r["agreement"] < 1.0 and r["mean_kl"] > 1e-6  # a fitted head follows, not exactly
