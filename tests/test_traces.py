"""The bench's numpy traces (profiles/traces.py) equal the device's compiled waveforms (profiles/waveforms.py)
at every instant, for every reference and load kind: the envelope check judges what the device will run."""

import numpy as np
import pytest

from profiles import kinds, traces, waveforms

REFERENCES = {  # parameters in each kind's order (kinds.REFERENCE_PARAMS), values a profile may hold
    "step": [(0.5, 1.0, 0.0), (-0.3, 0.0, 0.1), (0.2, 7.3, -0.4)],
    "sinusoid": [(0.2, 3.0, 0.0, 0.3), (0.01, 120.0, 0.1, -1.0), (-0.4, 0.05, 0.0, 0.0)],
    "multistep": [(0.3, 0.5, 0.0), (-0.6, 0.037, 0.2)],
    "triangle": [(0.2, 0.5, 0.0), (0.05, 11.0, -0.1)],
    "chirp": [(0.03, 0.5, 15.0, 10.0, 0.0), (0.1, 40.0, 1.0, 3.0, 0.2), (0.02, 2.0, 2.0, 1.0, 0.0)],
}
LOADS = {
    "none": [()],
    "constant": [(20.0,), (-3.5,)],
    "spring": [(50.0,), (-10.0,)],
    "sinusoid": [(10.0, 0.7, 0.0), (-4.0, 33.0, 2.5)],
    "damper": [(20.0,), (0.5,)],
}
# both sides of every switch (the step's instant, a chirp's end, each dwell) and a spread of times
T_S = np.unique(np.concatenate([np.linspace(0.0, 12.0, 1201), np.arange(0.0, 12.0, 0.037), [1.0, 7.3, 10.0, 3.0],
                                np.random.default_rng(14).uniform(0.0, 100.0, 400)]))


def _params(names, values):
    return kinds.pack(names, dict(zip(names, values, strict=True)))


def _compiled_reference(kind, p, t_s):
    out = np.empty((t_s.size, 4))
    for i, t in enumerate(t_s):
        waveforms.reference(kind, p, t, out[i])
    return out


@pytest.mark.parametrize("name", kinds.REFERENCE_KINDS)
def test_the_reference_trace_is_the_devices_reference(name):
    kind = kinds.REFERENCE_KINDS.index(name)
    for values in REFERENCES[name]:
        p = _params(kinds.REFERENCE_PARAMS[name], values)
        got, want = traces.reference_trace(kind, p, T_S), _compiled_reference(kind, p, T_S)
        # numpy's and LLVM's sin and cos may differ in the last bit; the phase of a long chirp amplifies it
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12 * max(1.0, float(np.abs(want).max())))


@pytest.mark.parametrize("name", kinds.LOAD_KINDS)
def test_the_load_trace_is_the_devices_load_torque(name):
    kind = kinds.LOAD_KINDS.index(name)
    rng = np.random.default_rng(7)
    theta, omega = rng.uniform(-1.0, 1.0, T_S.size), rng.uniform(-20.0, 20.0, T_S.size)
    for values in LOADS[name]:
        p = _params(kinds.LOAD_PARAMS[name], values)
        want = np.array([waveforms.load_torque(kind, p, t, a, w) for t, a, w in zip(T_S, theta, omega, strict=True)])
        np.testing.assert_allclose(traces.load_trace(kind, p, T_S, theta, omega), want, rtol=1e-12, atol=1e-12)


def test_every_kind_is_covered():
    assert set(REFERENCES) == set(kinds.REFERENCE_KINDS) and set(LOADS) == set(kinds.LOAD_KINDS)
