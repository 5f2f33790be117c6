"""Deploy as the device would answer: head_node's ``shots``, ``noise`` and ``device_model`` parameters.

Over a real head_node serving the shipped CartPole Angle head, every answer's logits equal the
in-process policy's with the same read-out configured (``vkd_policy.readout.configure_readout``; shots
drawn from the same seeded generator in the same order), on env frames whose action varies; a refused
value leaves the old read-out serving; /diagnostics names the read-out. Without ROS: what
``configure_readout`` sets and refuses.
"""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from vkd_env.errors import VkdError
from vkd_policy import load_policy, paths
from vkd_policy.readout import configure_readout

ROS2 = str(Path(sys.executable).parent / "ros2")
ENV = "cartpole"


def _policy(head: str = "angle"):
    return load_policy(paths.default_head_path(ENV, head), teacher=paths.default_teacher_path(ENV))


def _frames(n: int = 24) -> list[np.ndarray]:
    """Observations of one real episode of the Angle head (its action changes with them)."""
    from vkd_env.envs import make

    env, policy, out = make(ENV), _policy(), []
    obs, _ = env.reset(seed=5)
    for _ in range(n):
        out.append(obs)
        obs, *_ = env.step(int(policy.act(obs[None])[0]))
    env.close()
    return out


def test_configure_readout_sets_shots_noise_and_refuses_by_name():
    policy = _policy()
    obs = _frames(2)[1][None]
    exact = policy.logits(obs)[0]
    assert configure_readout(policy.head, 256, "", "", seed=3) == "256 shots"
    first = policy.logits(obs)[0]
    assert not np.allclose(first, exact, atol=1e-6)  # sampled <Z>, not the exact ones
    configure_readout(policy.head, 256, "", "", seed=3)
    assert np.array_equal(policy.logits(obs)[0], first)  # the same seed draws the same shots
    assert configure_readout(policy.head, 0, "depol=1e-2,readout=0.02", "") == "noise depol=1e-2,readout=0.02"
    noisy = policy.logits(obs)[0]
    assert not np.allclose(noisy, exact, atol=1e-4) and np.array_equal(policy.logits(obs)[0], noisy)
    assert configure_readout(policy.head, 0, "", "") == "exact"
    np.testing.assert_allclose(policy.logits(obs)[0], exact, rtol=0, atol=1e-6)
    for args, match in [((-1, "", ""), "shots=-1"), ((True, "", ""), "shots=True"),
                        ((0, "depol=2", ""), "noise='depol=2'"), ((0, "depol=1e-3", "FakeTorino"), "both set"),
                        ((0, "", "FakeNowhere"), "unknown device model")]:
        with pytest.raises(VkdError, match=match):
            configure_readout(policy.head, *args)
    d8 = _policy("d8")
    assert configure_readout(d8.head, 64, "", "").startswith("exact (classical head")


@pytest.mark.slow
def test_a_device_model_gives_its_effective_noise_and_a_small_device_is_refused():
    from vkd_policy import device
    from vkd_policy.noise import LocalNoiseModel

    policy = _policy()
    obs = _frames(2)[1][None]
    exact = policy.logits(obs)[0]
    assert configure_readout(policy.head, 0, "", "torino", seed=0) == "device model FakeTorino (fast route)"
    assert isinstance(policy.head.noise, LocalNoiseModel)
    on_device = policy.logits(obs)[0]
    assert not np.allclose(on_device, exact, atol=1e-4)
    # the same model the fast route of vkd_policy.device derives for these weights and that sample
    inputs, _ = device.random_inputs("angle", 0)
    model = device.effective_model(device.transpile_head("angle", inputs, policy.head.weights.detach().double().numpy(),
                                                         "FakeTorino", seed=0))
    policy.head.noise = model
    np.testing.assert_allclose(policy.logits(obs)[0], on_device, rtol=0, atol=1e-12)
    small = next(n for n in device.device_names() if device.load_backend(n).num_qubits < 8)
    with pytest.raises(VkdError, match="needs 8"):
        configure_readout(policy.head, 0, "", small)


@pytest.mark.ros
@pytest.mark.slow
def test_head_node_serves_shots_and_noise_as_set_and_keeps_the_old_setting_when_refused(procs):
    from test_head_node import HeadClient

    frames = _frames()
    ref = _policy()
    node = procs.start([ROS2, "run", "vkd_policy", "head_node", "--ros-args", "-p", "head:=angle",
                        "-p", "shots:=128", "-p", "readout_seed:=7"])
    client = HeadClient()

    def param_set(name, value):
        return subprocess.run([ROS2, "param", "set", "/head_node", name, value, "--timeout", "20"],
                              capture_output=True, text=True, timeout=60)

    stamp = iter(range(10_000, 20_000))

    def served(batch, what: str, first_timeout: float = 20.0) -> list:
        """Each frame answered as ``ref`` (its read-out set alike) answers it, in order; ``ref``'s logits."""
        wants = []
        for k, obs in enumerate(batch):  # the node's sampler draws in this order too
            a = client.ask(obs, next(stamp), timeout=first_timeout if k == 0 else 20)
            want = ref.logits(obs[None])[0]
            np.testing.assert_allclose(a.axes, want, rtol=0, atol=1e-5, err_msg=f"frame {k} with {what}")
            assert list(a.buttons) == [int(np.argmax(want))], f"frame {k} with {what}"
            wants.append(want)
        return wants

    try:
        configure_readout(ref.head, 128, "", "", seed=7)
        logits = served(frames[:8], "128 shots", first_timeout=60)
        exact = _policy().logits(np.stack(frames[:8]))
        assert not np.allclose(np.array(logits), exact, atol=1e-4)  # shots really were drawn
        client.spin_until(lambda: client.diagnostics.get("vkd/head_node", {}).get("readout") == "128 shots", 10,
                          what="diagnostics naming the read-out")
        done = param_set("noise", "depol=1e-2,depol2=2e-2,readout=0.03")
        assert done.returncode == 0, done.stdout + done.stderr
        configure_readout(ref.head, 128, "depol=1e-2,depol2=2e-2,readout=0.03", "", seed=7)
        served(frames[8:14], "128 shots and noise")
        refused = param_set("noise", "depol=3")
        assert refused.returncode != 0 and "depol" in refused.stdout + refused.stderr, refused.stdout + refused.stderr
        assert "Traceback" not in refused.stdout + refused.stderr
        served(frames[14:18], "the old read-out after a refused set")  # its sampler where it was
        done = param_set("shots", "0")
        assert done.returncode == 0, done.stdout + done.stderr
        configure_readout(ref.head, 0, "depol=1e-2,depol2=2e-2,readout=0.03", "", seed=7)
        served(frames[18:22], "noise, exact <Z>")
        assert node.poll() is None
        client.spin_until(lambda: client.diagnostics.get("vkd/head_node", {}).get("readout", "").startswith("noise"),
                          10, what="diagnostics naming the new read-out")
        assert client.diagnostics["vkd/head_node"]["shots"] == "0"
    finally:
        client.close()
    acts = [int(np.argmax(_policy().logits(o[None])[0])) for o in frames]
    assert 0 < sum(acts) < len(acts), "the frames must decide the action"
