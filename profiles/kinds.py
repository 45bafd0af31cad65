"""The waveforms' kind codes and parameter orders, which the profile model, the wire and the device share.

Plain data, no compiled code: the bench reads and checks profiles with these alone
(profiles/traces.py evaluates them for the envelope check); the device's compiled waveforms are in
profiles/waveforms.py.
"""

import numpy as np

# Kind codes; order is the code. On the wire they are the DBC's ReferenceKinds and LoadKinds value tables
# (profiles imports nothing of the drivers; tests/test_codec.py holds the two equal).
REFERENCE_KINDS = ("step", "sinusoid", "multistep", "triangle", "chirp")
LOAD_KINDS = ("none", "constant", "spring", "sinusoid", "damper")

# Parameter order per kind (names as in the TOML tables, SI units in the names).
REFERENCE_PARAMS = {
    "step": ("amplitude_rad", "start_s", "offset_rad"),
    "sinusoid": ("amplitude_rad", "frequency_hz", "offset_rad", "phase_rad"),
    # staircase: amplitude * (1, 2, 3, 2, 1, 0, -1, -2, -3, -2, -1, 0) / 3, one level per dwell_s
    "multistep": ("amplitude_rad", "dwell_s", "offset_rad"),
    # triangle wave: constant-rate sweeps, reversals at +-amplitude (backlash shows at each reversal)
    "triangle": ("amplitude_rad", "frequency_hz", "offset_rad"),
    # linear chirp from f0 to f1 over sweep_s, then f1; for the frequency response
    "chirp": ("amplitude_rad", "f0_hz", "f1_hz", "sweep_s", "offset_rad"),
}
MULTISTEP_LEVELS = (1.0, 2.0, 3.0, 2.0, 1.0, 0.0, -1.0, -2.0, -3.0, -2.0, -1.0, 0.0)
LOAD_PARAMS = {
    "none": (),
    "constant": ("torque_nm",),
    "spring": ("stiffness_nm_per_rad",),
    "sinusoid": ("amplitude_nm", "frequency_hz", "offset_nm"),
    # opposes motion like aerodynamic damping: the gear changes flank at every reversal
    "damper": ("damping_nms_per_rad",),
}
LOAD_SPRING = LOAD_KINDS.index("spring")
LOAD_DAMPER = LOAD_KINDS.index("damper")  # spring and damper follow the flap: the kernel re-reads them every substep
MAX_PARAMS = 8


def pack(names: tuple[str, ...], values: dict[str, float]) -> np.ndarray:
    """Kind parameters as the fixed-size array the compiled functions read."""
    arr = np.zeros(MAX_PARAMS)
    for i, name in enumerate(names):
        arr[i] = values[name]
    return arr
