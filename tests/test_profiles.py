"""Profile files: built-ins load; every kind of bad file is an error naming the key and the file."""

import pytest

from profiles import model
from profiles.errors import ProfileError

GOOD = """
name = "x"
duration_s = 1.0
[reference]
kind = "sinusoid"
amplitude_rad = 0.5
frequency_hz = 1
[load]
kind = "spring"
stiffness_nm_per_rad = 100
[limits]
rms_error_rad = { max = 0.01 }
"""


def write(tmp_path, text):
    path = tmp_path / "p.toml"
    path.write_text(text)
    return str(path)


def test_builtins_load():
    assert {"step", "sinusoid"} <= set(model.builtin_names())
    step = model.load("step")
    assert step.reference.params["amplitude_rad"] == 1.0
    sine = model.load("sinusoid")
    assert sine.reference.params["frequency_hz"] == 2.0  # sin(4 pi t)


def test_a_good_file_loads_with_defaults(tmp_path):
    p = model.load(write(tmp_path, GOOD))
    assert p.controller == "cnftsmc"
    assert p.reference.params["offset_rad"] == 0.0
    assert p.load.params == {"stiffness_nm_per_rad": 100.0}
    assert p.limits["rms_error_rad"].check(0.02) is False


@pytest.mark.parametrize(
    "edit, words",
    [
        (("duration_s = 1.0", "duration_s = 1.0\ncolour = 3"), ["unknown key 'colour'"]),
        (("duration_s = 1.0", 'duration_s = "long"'), ["'duration_s'", "a number", "'long'"]),
        (("duration_s = 1.0", ""), ["missing required key 'duration_s'"]),
        (("frequency_hz = 1", ""), ["missing required key 'reference.frequency_hz'"]),
        (('kind = "spring"', 'kind = "rubber"'), ["'load.kind'", "rubber"]),
        (("stiffness_nm_per_rad = 100", "stiffness = 100"), ["unknown key 'load.stiffness'"]),
        (("rms_error_rad = { max = 0.01 }", "speed = { max = 1 }"), ["unknown key 'limits.speed'"]),
        (("rms_error_rad = { max = 0.01 }", "rms_error_rad = { top = 1 }"), ["limits.rms_error_rad.top"]),
        (("duration_s = 1.0", "duration_s = -1.0"), ["'duration_s' must be > 0"]),
        (("[load]", "[load"), ["not valid TOML"]),
    ],
)
def test_bad_files_name_the_key_and_the_file(tmp_path, edit, words):
    path = write(tmp_path, GOOD.replace(*edit))
    with pytest.raises(ProfileError) as info:
        model.load(path)
    message = str(info.value)
    assert path in message
    for w in words:
        assert w in message


def test_unknown_profile_lists_the_builtins():
    with pytest.raises(ProfileError, match="step"):
        model.load("no-such-profile")
