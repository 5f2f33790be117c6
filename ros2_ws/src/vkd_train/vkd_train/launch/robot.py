"""``vkd launch``: one robot's loop (``env_node`` + ``head_node``) in a namespace, with one command.

ros2 launch is not installable from the package index; this is the one launch file vkd needs. Both
nodes start in ``--namespace`` on the shell's own ``ROS_DOMAIN_ID`` (unlike ``vkd record`` and the
benches, which take a private domain), so ``ros2 topic hz /robot1/vkd/action`` or ``ros2 lifecycle
set /robot1/head_node deactivate`` from another shell reaches them. Each finished episode is printed
as it comes; Ctrl-C (or SIGTERM) stops both nodes cleanly. The nodes' logs go to files in
``--log-dir``, whose path is printed.
"""
from __future__ import annotations

import argparse
import os
import signal
import time
from pathlib import Path

from vkd_env.errors import VkdError
from vkd_train.launch.processes import check_namespace


def _domain_of_shell() -> int:
    text = os.environ.get("ROS_DOMAIN_ID", "0") or "0"
    if not text.isdigit() or int(text) > 232:
        raise VkdError(f"ROS_DOMAIN_ID={text!r} is not a domain id in 0..232", "export ROS_DOMAIN_ID=0, or pass --domain-id")
    return int(text)


def run(args: argparse.Namespace) -> int:
    from vkd_env.topics import ACTION_TOPIC, OBS_TOPIC
    from vkd_policy import paths
    from vkd_train.launch.ros_eval import LoopStopped, RosLoop

    from vkd_env.envs import spec

    spec(args.env)  # an unknown id, no rgb_array render, continuous actions: refused before any node starts
    namespace = check_namespace(args.namespace)
    if args.episodes < 0:
        raise VkdError(f"--episodes {args.episodes} is negative", "pass --episodes N, or 0 to run until Ctrl-C")
    teacher = Path(args.teacher) if args.teacher else paths.default_teacher_path(args.env)
    ckpt = None
    if args.head != "teacher":
        ckpt = Path(args.head_checkpoint) if args.head_checkpoint else paths.default_head_path(args.env, args.head)
    for kind, path in (("teacher", teacher), ("head", ckpt)):
        if path is not None and not path.is_file():
            raise VkdError(f"the {kind} checkpoint {path} does not exist",
                           "pass --teacher / --head-checkpoint, or use a shipped head (docs/heads.md)")
    domain = args.domain_id if args.domain_id is not None else _domain_of_shell()
    from vkd_env.spin import StopFlag  # here: this module imports without rclpy

    stop = StopFlag()  # set by a signal handler: lock-free (vkd_env.spin.StopFlag says why)
    previous = {sig: signal.signal(sig, lambda *_: stop.set()) for sig in (signal.SIGINT, signal.SIGTERM)}
    where = f"{namespace} (ROS_DOMAIN_ID {domain})"
    print(f"vkd launch: starting env_node and head_node in {where} (Ctrl-C stops)", flush=True)

    def restore_handlers() -> None:
        for sig, handler in previous.items():
            signal.signal(sig, handler)

    try:  # start-up waits for discovery (up to a minute each); a Ctrl-C there ends it too
        loop = RosLoop(args.env, args.head, teacher, ckpt, seed=args.seed, episodes=args.episodes, domain=domain,
                       namespace=namespace, env_params={"resend_s": 5.0}, stop=stop.is_set)
    except LoopStopped as stopped:
        restore_handlers()
        print(f"vkd launch: {stopped} (a stop signal); the nodes it started are ended, their logs in {stopped.log_dir}",
              flush=True)
        return 0
    except BaseException:
        restore_handlers()
        raise
    loop.keep_logs = True
    name = loop.node.resolve_topic_name  # the names the nodes really use, resolved as rcl resolves them
    head = name("head_node")  # a node's name resolves like a topic's in its namespace
    print(f"vkd launch: {args.head} on {args.env} in {where}: {name(OBS_TOPIC)} -> {head} -> {name(ACTION_TOPIC)}; "
          f"node logs in {loop.log_dir}", flush=True)
    print("  Ctrl-C stops both nodes" + ("" if args.episodes == 0 else f"; ends after {args.episodes} episodes"),
          flush=True)
    shown = 0
    start = time.monotonic()

    def show() -> bool:
        nonlocal shown
        for e in sorted(loop.episodes[shown:], key=lambda e: int(e["episode"])):
            print(f"episode {e['episode']}: return {float(e['return']):.1f}, {e['length']} steps", flush=True)
        shown = len(loop.episodes)
        return stop.is_set() or (args.episodes > 0 and shown >= args.episodes)

    try:
        loop.spin_until(show, 10.0 ** 9, "the episodes")
    finally:
        loop.close()
        restore_handlers()
    returns = [float(e["return"]) for e in loop.episodes]
    mean = f", mean return {sum(returns) / len(returns):.1f}" if returns else ""
    print(f"vkd launch: stopped after {len(returns)} episodes in {time.monotonic() - start:.0f} s{mean}", flush=True)
    return 0
