"""Test profiles: the profile model and its validation, the waveforms, and the built-in TOML files."""
