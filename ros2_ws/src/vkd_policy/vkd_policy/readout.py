"""How a VQC head's <Z> values are read out when deployed: exactly, or as a device would answer.

:func:`configure_readout` sets a loaded head's finite shots (:mod:`vkd_policy.noise`: all qubits sampled
jointly, seeded), a noise model (a ``NoiseModel.parse`` spec) or an IBM device model (the fast route of
:mod:`vkd_policy.device`: the effective model of the head's circuit transpiled to that backend's
calibration). ``head_node`` calls it for its ``shots``, ``noise`` and ``device_model`` parameters; a
classical head has no circuit, so they do not apply to it (said in the description, never an error, so
``ros2 param set /head_node head d8`` still switches heads while they are set).
"""
from __future__ import annotations

from vkd_env.errors import VkdError

#: The most shots one read-out may take (a 1e7-shot frame would stall the loop for seconds).
MAX_SHOTS = 1_000_000


def check_readout(shots: int, noise: str, device_model: str) -> None:
    """A VkdError naming the parameter for values no head could take (before any checkpoint loads)."""
    if isinstance(shots, bool) or not isinstance(shots, int) or not 0 <= shots <= MAX_SHOTS:
        raise VkdError(f"parameter shots={shots!r} is not a shot count in 0..{MAX_SHOTS}",
                       "pass -p shots:=1024 (0: exact <Z>)")
    if noise.strip() and device_model.strip():
        raise VkdError(f"parameters noise={noise!r} and device_model={device_model!r} are both set",
                       "set one: a device model brings its own noise (clear the other with '')")
    if noise.strip():
        from vkd_policy.noise import NoiseModel

        try:
            NoiseModel.parse(noise)
        except ValueError as error:
            raise VkdError(f"parameter noise={noise!r}: {error}",
                           "pass e.g. -p noise:=depol=1e-3,depol2=1e-2,readout=0.02 ('' for none)") from None


def configure_readout(head, shots: int = 0, noise: str = "", device_model: str = "", seed: int = 0) -> str:
    """Set ``head``'s read-out and say what it is in one line; VkdError for a value that does not apply.

    ``shots`` 0 is the exact <Z>; ``noise`` ``""`` and ``device_model`` ``""`` are none. With a device
    model, the effective noise model comes from transpiling the head's circuit (its own weights, a generic
    sample input, transpiler seed ``seed``); the amplitude head's layout depends on the features, so one
    generic sample stands for all (docs/hardware.md). Shots are drawn with a generator seeded ``seed``."""
    check_readout(shots, noise, device_model)
    kind = getattr(head, "kind", None)
    if kind not in ("angle", "amplitude"):
        if shots or noise.strip() or device_model.strip():
            return "exact (classical head: shots, noise and device_model apply to the VQC heads only)"
        return "exact"
    import torch

    model, what = None, []
    if noise.strip():
        from vkd_policy.noise import NoiseModel

        model = NoiseModel.parse(noise)
        what.append(f"noise {noise.strip()}")
    elif device_model.strip():
        from vkd_policy import device

        name = device.resolve(device_model)
        device.check_fits(device.load_backend(name), kind)
        inputs, _ = device.random_inputs(kind, seed)
        weights = head.weights.detach().to(torch.float64).cpu().numpy()
        model = device.effective_model(device.transpile_head(kind, inputs, weights, name, seed=seed))
        what.append(f"device model {name} (fast route)")
    head.shots = int(shots) or None
    head.noise = model
    head.generator = torch.Generator().manual_seed(int(seed)) if shots else None
    if shots:
        what.insert(0, f"{shots} shots")
    return ", ".join(what) or "exact"
