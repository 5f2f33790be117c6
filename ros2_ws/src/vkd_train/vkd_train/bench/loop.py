"""``vkd bench loop``: the lockstep loop over ROS 2 against the same loop in one process.

For each head: ``env_node`` + ``head_node`` (real processes, lockstep) run ``--steps`` steps;
reported are lockstep steps/s and the frame->action latency p50/p99 as env_node measures it (from
publishing an observation to receiving the action that answers it), side by side with the
in-process loop (``PixelEnv.step``, or ``GymPixelEnv.step`` for a gymnasium id, + ``Policy.act`` at batch 1:
steps/s and policy latency). Targets on 2 cores: >= 400 lockstep steps/s with the angle head; p99 frame->action
<= 5 ms. Heads without a shipped checkpoint are benchmarked with freshly initialised weights (speed does not
depend on the weights); the teacher is the shipped one for ``--env`` (``models/teachers/<env>_seed0.pt``: an env
without one is refused before any node starts, with the ``vkd teacher`` command that makes it).

``--input`` picks how frames reach the head (several side by side in one run, ratios printed):
``stacked`` (env_node's 8UC4 stacks, the fast path), ``mono8`` (84x84 grey frames, the head stacks
them), ``rgb8`` (full-size renders from gymnasium's renderer), ``png`` (PNG-compressed mono8),
``jpeg`` (full-size renders JPEG-compressed at quality 95, read from the compressed topic only).
Targets: stacked >= 0.6x in process; mono8 >= 0.9x stacked; rgb8 >= 100 steps/s with p99 <= 20 ms.
Every route prints the mean return of the episodes that ended while it was measured (each route's
own window). JPEG is lossy: its returns are compared with the lossless full-size route's over the
same episode numbers (same seeds, same renderer), never claimed equal.

``--soak N`` runs N lockstep steps in one input mode and checks that no step was lost or repeated
(env_node's counters) and that the resident memory of both nodes grew by less than 20 MB from step
10 000 (or a tenth of N) to the end.
"""
from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np

from vkd_train.launch.processes import check_namespace

HEADS = ("teacher", "d512", "d16", "d8", "angle", "amplitude")
TARGET_STEPS, TARGET_P99 = 400.0, 5.0
# input -> (env_node parameters, head_node parameters)
INPUTS = {
    "stacked": ({}, {}),
    "mono8": ({"publish": "frames", "frame_format": "mono8"}, {"input": "frames"}),
    "rgb8": ({"publish": "frames", "frame_format": "rgb8"}, {"input": "frames"}),
    "png": ({"publish": "frames", "frame_format": "mono8", "compressed": "true"}, {"input": "frames"}),
    "jpeg": ({"publish": "frames", "frame_format": "rgb8", "compressed": "true", "compression": "jpeg"},
             {"input": "frames", "image_transport": "compressed"}),
}
SOAK_RSS_MB = 20.0


def in_process(policy, env: str, steps: int, seed: int) -> dict:
    import torch

    from vkd_env.envs import GymPixelEnv, PixelEnv, _builtin

    torch.set_num_threads(1)
    name = _builtin(env)
    e = PixelEnv(name) if name is not None else GymPixelEnv(env)
    obs, _ = e.reset(seed=seed)
    lat = []
    start = time.perf_counter()
    for _ in range(steps):
        t0 = time.perf_counter()
        a = int(policy.act(obs)[0])
        lat.append(1000 * (time.perf_counter() - t0))
        obs, _, term, trunc, _ = e.step(a)
        if term or trunc:
            obs, _ = e.reset()
    wall = time.perf_counter() - start
    return {"steps_per_s": steps / wall, "policy_p50_ms": float(np.percentile(lat, 50)),
            "policy_p99_ms": float(np.percentile(lat, 99))}


def _rss_mb(proc) -> float:
    """Resident memory of a node started through the ``ros2`` stand-in: the process and its children."""
    def rss(pid: int) -> float:
        try:
            for line in Path(f"/proc/{pid}/status").read_text().splitlines():
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024
        except OSError:
            pass
        return 0.0

    def children(pid: int) -> list[int]:
        try:
            return [int(c) for t in Path(f"/proc/{pid}/task").iterdir()
                    for c in (t / "children").read_text().split()]
        except OSError:
            return []

    todo, total = [proc.pid], 0.0
    while todo:
        pid = todo.pop()
        total += rss(pid)
        todo += children(pid)
    return total


def over_ros(env: str, head: str, teacher: Path, ckpt: Path | None, steps: int, seed: int,
             input: str = "stacked", soak: bool = False, namespace: str = "/") -> dict:
    from vkd_train.launch.ros_eval import RosLoop

    env_params, head_params = INPUTS[input]
    loop = RosLoop(env, head, teacher, ckpt, seed=seed, episodes=0, env_params=env_params, head_params=head_params,
                   namespace=namespace)
    try:
        d = lambda: loop.diagnostics.get("vkd/env_node", {})  # noqa: E731
        loop.spin_until(lambda: int(d().get("steps", 0)) >= 20, 120, "the loop to start")
        s0, t0 = int(d()["steps"]), time.monotonic()
        rss = None
        if soak:  # memory from a tenth of the way in (at most step 10 000) to the end
            warm = min(10_000, steps // 10)
            loop.spin_until(lambda: int(d().get("steps", 0)) >= s0 + warm, 3600, f"{warm} steps")
            rss = (_rss_mb(loop.env_proc), _rss_mb(loop.head))
        loop.spin_until(lambda: int(d().get("steps", 0)) >= s0 + steps, 3600 if soak else 600, f"{steps} steps")
        s1, t1 = int(d()["steps"]), time.monotonic()
        diag = d()
        ended = [float(e["return"]) for e in loop.episodes if t0 <= e["_received"] <= t1]
        head_diag = dict(loop.diagnostics.get("vkd/head_node", {}))
        out = {"input": input, "steps_per_s": (s1 - s0) / (t1 - t0), "frame_to_action_p50_ms": float(diag["wait_p50_ms"]),
               "frame_to_action_p99_ms": float(diag["wait_p99_ms"]), "returns": ended,
               "episode_returns": {int(e["episode"]): float(e["return"]) for e in loop.episodes}}
        if soak:
            end = (_rss_mb(loop.env_proc), _rss_mb(loop.head))
            out.update(steps=s1 - s0, env_counts={k: int(diag[k]) for k in ("stale", "duplicate", "resent", "rematched",
                                                                              "malformed", "pauses")},
                       head_frames=int(head_diag.get("frames", 0)), head_actions=int(head_diag.get("actions", 0)),
                       rss_growth_mb={"env_node": end[0] - rss[0], "head_node": end[1] - rss[1]})
    finally:
        loop.close()
    return out


def shipped_teacher(env: str) -> Path:
    """The shipped teacher the bench runs for ``env``; an unknown env, or one without a shipped teacher, is refused
    (VkdError) before any node starts."""
    from vkd_env.envs import spec
    from vkd_policy.paths import shipped_teacher as teacher_of

    spec(env)  # an unknown id, no rgb_array render, continuous actions: refused first
    return teacher_of(env)


def head_checkpoint(env: str, head: str, teacher: Path, tpol, tmp: Path) -> Path | None:
    """The shipped ``head`` for ``env``, else one with freshly initialised weights written into ``tmp`` (speed
    does not depend on the weights); None for the teacher itself."""
    from vkd_policy import make_head
    from vkd_policy.paths import default_head_path
    from vkd_policy.policy import save_head

    if head == "teacher":
        return None
    ckpt = default_head_path(env, head)
    if not ckpt.is_file():
        ckpt = tmp / f"{head}.pt"
        save_head(ckpt, head, make_head(head, tpol.n_actions), tpol.n_actions, tpol.metadata["env_id"],
                  tpol.metadata["encoder_sha256"], str(teacher), {"bench": True})
    return ckpt


def measure(env: str, steps: int, seed: int, heads=HEADS, inputs=("stacked",), namespace: str = "/") -> list[dict]:
    from vkd_policy import load_policy

    teacher = shipped_teacher(env)
    tmp = Path(tempfile.mkdtemp(prefix="vkd-bench-loop-"))
    tpol = load_policy(teacher)
    rows = []
    for head in heads:
        ckpt = head_checkpoint(env, head, teacher, tpol, tmp)
        policy = tpol if head == "teacher" else load_policy(ckpt, teacher=teacher)
        local = in_process(policy, env, min(steps, 2000), seed)
        for kind in inputs:
            rows.append({"head": head, "in_process": local, "ros": over_ros(env, head, teacher, ckpt, steps, seed, kind,
                                                                                 namespace=namespace)})
    return rows


def soak(env: str, steps: int, seed: int, head: str, input: str, namespace: str = "/") -> dict:
    from vkd_policy import load_policy

    teacher = shipped_teacher(env)
    with tempfile.TemporaryDirectory(prefix="vkd-bench-soak-") as tmp:
        ckpt = head_checkpoint(env, head, teacher, load_policy(teacher), Path(tmp))
        r = over_ros(env, head, teacher, ckpt, steps, seed, input, soak=True, namespace=namespace)
    c = r["env_counts"]
    # lockstep: every step applied exactly one answer; nothing refused or answered twice, no answer missing
    r["no_lost_or_repeated_step"] = c["stale"] == c["duplicate"] == c["malformed"] == 0
    r["memory_ok"] = max(r["rss_growth_mb"].values()) < SOAK_RSS_MB
    return r


def mean_return(returns: list[float]) -> str:
    """``"487.5 (4)"``: the mean return and how many episodes ended; ``"- (0)"`` when none did."""
    return f"{np.mean(returns):.1f} ({len(returns)})" if returns else "- (0)"


def run(args: argparse.Namespace) -> int:
    inputs = tuple(dict.fromkeys(args.input))
    if args.soak:
        r = soak(args.env, args.soak, args.seed, args.heads[0], inputs[0], check_namespace(args.namespace))
        if args.json:
            print(json.dumps(r, indent=2))
        else:
            print(f"soak: {r['steps']} lockstep steps, head {args.heads[0]}, input {inputs[0]}: {r['steps_per_s']:.0f} "
                  f"steps/s, p99 {r['frame_to_action_p99_ms']:.2f} ms")
            print(f"  env_node counters {r['env_counts']}; head frames {r['head_frames']}, actions {r['head_actions']}")
            print(f"  lost or repeated steps: {'none' if r['no_lost_or_repeated_step'] else 'SOME'}")
            print(f"  resident memory growth: env_node {r['rss_growth_mb']['env_node']:+.1f} MB, head_node "
                  f"{r['rss_growth_mb']['head_node']:+.1f} MB (target < {SOAK_RSS_MB:.0f} MB): "
                  f"{'met' if r['memory_ok'] else 'NOT met'}")
        return 0 if r["no_lost_or_repeated_step"] and r["memory_ok"] else 1
    rows = measure(args.env, args.steps, args.seed, tuple(args.heads), inputs, check_namespace(args.namespace))
    if args.json:
        print(json.dumps(rows, indent=2))
        return 0
    print(f"{'head':10s} {'input':8s} {'ROS steps/s':>12s} {'p50 ms':>8s} {'p99 ms':>8s} {'return (episodes)':>18s} | "
          f"{'in-process steps/s':>19s} {'policy p99 ms':>14s} {'ROS/in-proc':>12s}")
    for r in rows:
        ros, loc = r["ros"], r["in_process"]
        print(f"{r['head']:10s} {ros['input']:8s} {ros['steps_per_s']:12.0f} {ros['frame_to_action_p50_ms']:8.2f} "
              f"{ros['frame_to_action_p99_ms']:8.2f} {mean_return(ros['returns']):>18s} | {loc['steps_per_s']:19.0f} "
              f"{loc['policy_p99_ms']:14.2f} {ros['steps_per_s'] / loc['steps_per_s']:11.2f}x")
    for head in dict.fromkeys(r["head"] for r in rows):
        by = {r["ros"]["input"]: r for r in rows if r["head"] == head}
        if "stacked" in by:
            st = by["stacked"]["ros"]
            ratio = st["steps_per_s"] / by["stacked"]["in_process"]["steps_per_s"]
            print(f"{head} stacked: {ratio:.2f}x in process (target >= 0.6), p99 {st['frame_to_action_p99_ms']:.2f} ms "
                  f"(target <= {TARGET_P99:.0f}): {'met' if ratio >= 0.6 and st['frame_to_action_p99_ms'] <= TARGET_P99 else 'NOT met'}")
            for kind in ("mono8", "png"):
                if kind in by:
                    q = by[kind]["ros"]["steps_per_s"] / st["steps_per_s"]
                    target = " (target >= 0.9)" if kind == "mono8" else ""
                    print(f"{head} {kind}: {q:.2f}x stacked{target}" + (f": {'met' if q >= 0.9 else 'NOT met'}" if target else ""))
        if "rgb8" in by:
            q = by["rgb8"]["ros"]
            ok = q["steps_per_s"] >= 100 and q["frame_to_action_p99_ms"] <= 20
            print(f"{head} rgb8 full size: {q['steps_per_s']:.0f} steps/s (target >= 100), p99 "
                  f"{q['frame_to_action_p99_ms']:.2f} ms (target <= 20): {'met' if ok else 'NOT met'}")
        if "jpeg" in by:
            j = by["jpeg"]["ros"]
            ref = by.get("rgb8")  # the same renderer, so episode k has the same seed and start on both routes
            if ref:
                common = sorted(set(j["episode_returns"]) & set(ref["ros"]["episode_returns"]))
                versus = (f"return {mean_return([j['episode_returns'][k] for k in common])} against "
                          f"{mean_return([ref['ros']['episode_returns'][k] for k in common])} lossless rgb8 over the "
                          "same episodes (seeds)")
            else:
                versus = f"return {mean_return(j['returns'])} (add --input rgb8 for the lossless comparison)"
            print(f"{head} jpeg (quality 95, lossy): {j['steps_per_s']:.0f} steps/s, {versus}; not claimed equal")
    return 0
