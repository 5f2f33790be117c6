"""``vkd record``: teacher rollouts over ROS 2 into a KD bag.

Starts ``recorder`` and ``env_node`` as real ROS 2 processes (``ros2 run``) in lockstep, on a
private DDS domain (``--domain-id``, default: one in 51..100 derived from the process id) so
no other node on your network can answer or disturb the recording, shows a progress bar per
episode, and prints what was recorded. Ctrl-C (any number of them) or SIGTERM stops both cleanly: the bag
keeps every completed step. The nodes run in their own process groups, stopped by this command, so a stop
reaches each node itself whichever ``ros2`` started it.
"""
from __future__ import annotations

import argparse
import os
import re
import signal
import subprocess
import sys
import tempfile
import threading
from pathlib import Path

from vkd_env.envs import spec
from vkd_env.errors import VkdError
from vkd_train.bags.provenance import build as provenance
from vkd_train.launch.processes import check_namespace, namespace_args, private_domain, ros2_command, signal_group


def run(args: argparse.Namespace) -> int:
    import json

    from vkd_policy import load_policy

    out, teacher = Path(args.out), Path(args.teacher)
    if out.exists():
        raise VkdError(f"{out} already exists; a bag is never overwritten", "choose a new --out")
    policy = load_policy(teacher, expect_head="teacher")  # refuse a bad teacher before starting anything
    task = spec(args.env)  # unknown ids, no rgb_array render, continuous actions: refused before any node starts
    if policy.metadata["env_id"] != task.id:
        raise VkdError(f"{teacher} is a teacher for {policy.metadata['env_id']}, not {task.id}",
                       "pass --env matching the teacher")
    steps = getattr(args, "steps", None)
    if steps is not None:
        if steps < 1:
            raise VkdError("--steps must be at least 1")
        args.episodes = 0  # env_node runs until the recorder has its steps
    elif args.episodes < 1:
        raise VkdError("--episodes must be at least 1")
    if args.domain_id is None:
        domain = private_domain()
    else:
        domain = args.domain_id
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    import base64

    prov = base64.b64encode(json.dumps(provenance(teacher, args.env, args.seed, args.episodes or -1)
                                       | ({"min_steps": steps} if steps else {})).encode()).decode()
    ros2 = ros2_command()
    ns = namespace_args(check_namespace(getattr(args, "namespace", "/")))
    from vkd_env.spin import StopFlag  # here: this module imports without rclpy

    # Ctrl-C (a terminal sends it to the whole group, often several times) and SIGTERM only set a flag, from
    # before the first process starts: the wait below then stops both nodes and waits for the recorder to close
    # the bag, however many signals follow (a KeyboardInterrupt could land inside that clean-up)
    stop = StopFlag()
    previous = {sig: signal.signal(sig, lambda *_: stop.set()) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        return _record(args, teacher, out, steps, env, prov, ros2, ns, stop)
    finally:
        for sig, handler in previous.items():  # after a stop, the tail of a burst must not raise at exit
            signal.signal(sig, signal.SIG_IGN if stop.is_set() else handler)


#: how long a stopped recorder may take to close its bag before it is killed (the bag then needs a repair)
CLOSE_WAIT_S = 120.0


def _record(args, teacher: Path, out: Path, steps, env: dict, prov: str, ros2: str, ns: list, stop) -> int:
    """Start the recorder and env_node, follow the recorder to the end (or to ``stop``); the exit code."""
    from tqdm import tqdm

    recorder = subprocess.Popen([ros2, "run", "vkd_train", "recorder", "--ros-args", *ns, "-p", f"teacher:={teacher}",
                                 "-p", f"out:={out}", "-p", f"episodes:={args.episodes}", "-p", f"min_steps:={steps or 0}",
                                 "-p", f"provenance_b64:={prov}"],
                                env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                start_new_session=True)
    env_log = tempfile.NamedTemporaryFile("w+", prefix="vkd-record-env_node-", suffix=".log", delete=False)
    with env_log:  # a file, not an unread pipe: a full pipe would block the env node
        env_node = subprocess.Popen([ros2, "run", "vkd_env", "env_node", "--ros-args", *ns, "-p", f"env:={args.env}",
                                     "-p", f"seed:={args.seed}", "-p", f"episodes:={args.episodes}"],
                                    env=env, stdin=subprocess.DEVNULL, stdout=env_log, stderr=subprocess.STDOUT,
                                    start_new_session=True)
    bar = tqdm(total=steps or args.episodes, desc=f"record {out.name}", unit="step" if steps else "ep")
    lines: list[str] = []
    returns: list[float] = []

    def follow():
        for line in recorder.stdout:
            lines.append(line)
            m = re.search(r"episode (\d+): return ([-0-9.e]+), (\d+) steps \((\d+) recorded\)", line)
            if m:
                returns.append(float(m.group(2)))
                bar.set_postfix(ret=m.group(2), episodes=len(returns))
                bar.update(int(m.group(3)) if steps else 1)

    reader = threading.Thread(target=follow, daemon=True)
    reader.start()
    try:
        while recorder.poll() is None and not stop.is_set():
            stop.wait(0.2)
        if recorder.poll() is None:  # stopped while recording (a stop after the recorder finished changes nothing)
            # the nodes are in groups of their own: a terminal's Ctrl-C reached this process only, so each
            # node is told here (the recorder treats any number of SIGINTs as one)
            for p in (recorder, env_node):
                if p.poll() is None:
                    signal_group(p, signal.SIGINT)
            try:
                code = recorder.wait(timeout=CLOSE_WAIT_S)
            except subprocess.TimeoutExpired:
                signal_group(recorder, signal.SIGKILL)
                code = recorder.wait()
            reader.join(timeout=5)
            bar.close()
            if code == 0:
                print(f"vkd record: interrupted; {out} was closed with every completed step (`vkd bag info {out}`)",
                      file=sys.stderr)
            else:
                print(f"vkd record: interrupted; the recorder exited with code {code}:\n{''.join(lines[-8:])}"
                      f"run `vkd bag repair {out}` if the bag does not read", file=sys.stderr)
            try:
                env_node.wait(timeout=20)
            except subprocess.TimeoutExpired:
                signal_group(env_node, signal.SIGKILL)
                env_node.wait()
            Path(env_log.name).unlink(missing_ok=True)
            return 130
        code = recorder.wait()
    finally:
        reader.join(timeout=5)
        bar.close()
    if env_node.poll() is None:
        if steps:
            signal_group(env_node, signal.SIGINT)  # it serves forever in --steps mode
        try:
            env_node.wait(timeout=10)
        except subprocess.TimeoutExpired:
            signal_group(env_node, signal.SIGINT)
            env_node.wait(timeout=10)
    if code != 0:
        tail = "".join(lines[-8:])
        env_tail = Path(env_log.name).read_text(errors="replace")[-1200:]
        raise VkdError(f"the recorder stopped with exit code {code}:\n{tail}\nenv_node ({env_log.name}):\n{env_tail}",
                       f"see the message above; a partial bag is readable, `vkd bag repair {out}` if it is not")
    Path(env_log.name).unlink(missing_ok=True)
    mean = sum(returns) / len(returns) if returns else float("nan")
    print(f"recorded {len(returns)} episodes into {out} (mean return {mean:.1f}); inspect with `vkd bag info {out}`")
    return 0
