"""The devices' own settings, beside the DSP's control parameters: the watchdog, the telemetry rate, the trips.

They travel as parameters too (the DBC's EmaParameters from index 256, LoadSimParameters), and these are
the firmware's defaults; docs/protocol.md lists them. ``name: (default, unit, meaning)``.
"""

EMA_DEVICE_PARAMS = {
    "watchdog_timeout_s": (0.25, "s", "armed or running with no host heartbeat for this long: fault watchdog"),
    "telemetry_hz": (1000.0, "Hz", "telemetry samples per second; must divide current_loop_hz"),
    "travel_limit_rad": (1.5, "rad", "|theta_s| beyond this: fault over_travel"),
    "overcurrent_trip_a": (20.0, "A", "|i_q| beyond this: fault overcurrent"),
}
LOAD_SIM_DEVICE_PARAMS = {
    "watchdog_timeout_s": (0.25, "s", "armed or running with no host heartbeat for this long: fault watchdog"),
    "telemetry_hz": (1000.0, "Hz", "telemetry samples per second (the EMA's rate: both share the run's timeline)"),
    "torque_limit_nm": (300.0, "N·m", "|commanded torque| beyond this: fault over_torque (checked at arm for"
                                      " constant and sinusoidal schedules)"),
}
