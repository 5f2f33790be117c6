"""Per-step traces of a loop over ROS, to compare with :func:`vkd_train.learn.evaluation.trace`.

A :class:`StepTrace` listens beside a running loop to the observations, actions and transitions,
and turns them into one record per applied step: episode, t, the hash of the observation the env
published, and the logits and action that answered it. :func:`assert_same_steps` compares two
traces step by step and names the first step that differs (a return says nothing of which frame
went wrong, and equal returns of a policy that ignores its frames prove nothing).
"""
from __future__ import annotations

import numpy as np
from sensor_msgs.msg import Image, JointState, Joy

from vkd_env.topics import ACTION_QOS, EPISODE_SUB_QOS, OBS_SUB_QOS, image_to_observation, stamp_to_ns
from vkd_train.learn.evaluation import observation_sha256


class StepTrace:
    """Observations (by stamp), actions (by stamp) and applied transitions seen on ``node``."""

    def __init__(self, node, prefix: str = "vkd"):
        self.observations: dict[int, list[str]] = {}  # stamp -> hashes of every copy published
        self.actions: dict[int, list[tuple[str, list[float], list[int]]]] = {}  # stamp -> (head, logits, buttons)
        self.transitions: list[tuple[int, int, int, float, int]] = []  # (stamp, episode, t, reward, applied action)
        self.per_episode: dict[int, int] = {}  # episode -> transitions seen (count() without a pass over them all)
        self.last_stamp: dict[int, int] = {}  # episode -> stamp of its latest transition
        node.create_subscription(Image, f"{prefix}/observation", self._on_obs, OBS_SUB_QOS)
        node.create_subscription(Joy, f"{prefix}/action", self._on_action, ACTION_QOS)
        node.create_subscription(JointState, f"{prefix}/transition", self._on_transition, EPISODE_SUB_QOS)

    def _on_obs(self, msg: Image) -> None:
        try:
            digest = observation_sha256(image_to_observation(msg))
        except ValueError:
            digest = "malformed"
        self.observations.setdefault(stamp_to_ns(msg.header.stamp), []).append(digest)

    def _on_action(self, msg: Joy) -> None:
        self.actions.setdefault(stamp_to_ns(msg.header.stamp), []).append(
            (msg.header.frame_id, [float(x) for x in msg.axes], [int(b) for b in msg.buttons]))

    def _on_transition(self, msg: JointState) -> None:
        stamp, episode = stamp_to_ns(msg.header.stamp), int(msg.position[3])
        self.transitions.append((stamp, episode, int(msg.position[4]), float(msg.position[0]), int(msg.velocity[0])))
        self.per_episode[episode] = self.per_episode.get(episode, 0) + 1
        self.last_stamp[episode] = stamp

    # cheap enough for a spin_until predicate, evaluated after every callback: steps() builds a record per
    # step, and a predicate that grows with the run slows the listener until writers block on it
    def count(self, episodes: range) -> int:
        """How many transitions of ``episodes`` arrived."""
        return sum(n for k, n in self.per_episode.items() if k in episodes)

    def last_answered(self, episodes: range) -> bool:
        """Whether the latest transition of ``episodes`` has its answer here (one writer, in order: then so
        has every earlier one)."""
        latest = max((k for k in self.last_stamp if k in episodes), default=None)
        return latest is not None and any(len(a[2]) == 1 for a in self.actions.get(self.last_stamp[latest], []))

    def steps(self, episodes: range | None = None) -> list[dict]:
        """One record per applied step of ``episodes`` (default all), in the order the env applied them."""
        out = []
        for stamp, episode, t, reward, applied in self.transitions:
            if episodes is not None and episode not in episodes:
                continue
            hashes = [h for h in self.observations.get(stamp, []) if h != "malformed"]
            answers = [a for a in self.actions.get(stamp, []) if len(a[2]) == 1]
            out.append({"episode": episode, "t": t, "stamp": stamp, "reward": reward,
                        "obs_sha256": hashes[0] if hashes else None,
                        "obs_copies": sorted(set(hashes)),
                        "logits": answers[0][1] if answers else None,
                        "action": answers[0][2][0] if answers else None,
                        "applied": applied,
                        "head": answers[0][0] if answers else None})
        return out


def assert_same_steps(got: list[dict], want: list[dict], logits_atol: float = 1e-5, what: str = "over ROS",
                      unseen: int = 0, observations_optional: bool = False, min_seen: float = 0.5) -> None:
    """Every step equal: same (episode, t), observation hash, action and logits (to ``logits_atol``), and
    the action the env applied is the one answered.

    ``unseen``: how many steps may lack the answer as this listener saw it (a head restarted mid-run can
    answer before the listener has discovered it); for those the action the env applied must still be
    the in-process one, and only the logits go unchecked.

    A step whose observation this listener did not see is still checked on its action and logits: the
    env's observation writer keeps depth 1, so a listener lagging behind (a loaded machine) can miss a
    copy the head did get (with another process keeping a core busy, 16 % of them were missed in one
    run). At least ``min_seen`` of the steps must have their observation seen and equal;
    an observation seen with other bytes always fails. ``observations_optional``: no such share (the
    policy did not read that topic at all, e.g. a head on camera frames)."""
    assert len(got) == len(want), f"{what}: {len(got)} steps, in process {len(want)}"
    missed = 0
    for k, (g, w) in enumerate(zip(got, want)):
        where = f"{what}: step {k} (episode {w['episode']}, t {w['t']})"
        assert (g["episode"], g["t"]) == (w["episode"], w["t"]), f"{where}: got episode {g['episode']}, t {g['t']}"
        if g["obs_sha256"] is None:
            missed += 1  # this listener lagged behind the depth-1 writer: logits and action are still checked
        else:
            assert g["obs_sha256"] == w["obs_sha256"], f"{where}: the observation differs"
        assert len(g.get("obs_copies", [g["obs_sha256"]])) <= 1, f"{where}: copies of one stamp differ"
        if "applied" in g:
            assert g["applied"] == w["action"], f"{where}: the env applied {g['applied']}, in process {w['action']}"
        if g["action"] is None and unseen > 0:
            unseen -= 1
            continue
        assert g["action"] == w["action"], f"{where}: action {g['action']}, in process {w['action']}"
        assert g["logits"] is not None and np.allclose(g["logits"], w["logits"], rtol=0, atol=logits_atol), (
            f"{where}: logits {g['logits']} vs {w['logits']}")
        if "reward" in g and "reward" in w:
            assert g["reward"] == w["reward"], f"{where}: reward {g['reward']} vs {w['reward']}"
    if not observations_optional:
        assert len(got) - missed >= min_seen * len(got), (
            f"{what}: this listener saw only {len(got) - missed} of {len(got)} observations")


def action_shares(steps: list[dict], n_actions: int) -> np.ndarray:
    return np.bincount([s["action"] for s in steps], minlength=n_actions) / max(1, len(steps))


def whole_episodes(loop, episodes: range, timeout: float = 120) -> list[dict]:
    """Wait until ``episodes`` have ended and every step of them is here with its answer; their steps."""
    loop.spin_until(lambda: {int(e["episode"]) for e in loop.episodes} >= set(episodes), timeout, f"episodes {episodes}")
    lengths = {int(e["episode"]): int(e["length"]) for e in loop.episodes}
    total = sum(lengths[k] for k in episodes)
    loop.spin_until(lambda: loop.attached.count(episodes) >= total, 120, "every transition")
    # a step's answer and its transition travel on two topics: the last answers may still be on the way
    # (one writer, in order: once the last step's answer is here, every earlier one is)
    loop.spin_until(lambda: loop.attached.last_answered(episodes), 10, "the last step's answer")
    return loop.attached.steps(episodes)


def ros_trace(env, head, teacher, ckpt, n: int, seed: int, env_params: dict | None = None,
              head_params: dict | None = None, **loop_options):
    """The first ``n`` whole episodes over ROS that the listener saw from their first step on:
    (episodes, their steps, the episode results, head_node's diagnostics once they count every answer).
    ``loop_options`` go to :class:`RosLoop` (``namespace``, ``domain``)."""
    from vkd_train.launch.ros_eval import RosLoop

    loop = RosLoop(env, head, teacher, ckpt, seed=seed, episodes=0, attach=StepTrace,
                   env_params={"resend_s": 60.0, **(env_params or {})}, head_params=head_params, **loop_options)
    episodes = range(loop.first_episode, loop.first_episode + n)
    try:
        got = whole_episodes(loop, episodes, 300)
        total = len(got)
        answered = lambda: int(loop.diagnostics.get("vkd/head_node", {}).get("actions", 0))  # noqa: E731
        loop.spin_until(lambda: answered() >= total, 10, "head diagnostics counting every answer")  # 1 Hz
        return episodes, got, list(loop.episodes), dict(loop.diagnostics["vkd/head_node"])
    finally:
        loop.close()
