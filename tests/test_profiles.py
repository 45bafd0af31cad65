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
        (("duration_s = 1.0", "duration_s = -1.0"), ["'duration_s' must be in [0.01, 86400] s", "-1.0"]),
        (("duration_s = 1.0", "duration_s = 1e9"), ["'duration_s' must be in [0.01, 86400] s"]),
        (("duration_s = 1.0", "duration_s = 1e-9"), ["'duration_s' must be in"]),
        (("frequency_hz = 1", "frequency_hz = 1e5"), ["'reference.frequency_hz' must be in [0.001, 1000] Hz"]),
        (("frequency_hz = 1", "frequency_hz = 0"), ["'reference.frequency_hz' must be in"]),
        (("amplitude_rad = 0.5", "amplitude_rad = 1e39"), ["'reference.amplitude_rad' must be in [-10, 10] rad"]),
        (("stiffness_nm_per_rad = 100", "stiffness_nm_per_rad = 1e300"), ["'load.stiffness_nm_per_rad' must be in"]),
        (("rms_error_rad = { max = 0.01 }", "rms_error_rad = { max = 1e300 }"), ["'limits.rms_error_rad.max'"]),
        (('name = "x"', 'name = "x/../../../../../ESCAPED"'), ["key 'name' may hold only", "'/'"]),
        (('name = "x"', r'name = "x\u0000y"'), ["key 'name' holds a control character"]),
        (('name = "x"', 'name = ""'), ["key 'name' must have 1 to 64 characters"]),
        (('name = "x"', f'name = "{"n" * 65}"'), ["key 'name' must have 1 to 64 characters, but got 65"]),
        (('name = "x"', 'name = "x"\n' r'description = "a\u0007b"'), ["key 'description' holds a control character"]),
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


def test_a_file_that_is_not_utf8_is_one_line(tmp_path):
    path = tmp_path / "p.toml"
    path.write_bytes(GOOD.encode().replace(b'"x"', b'"\xff\xfe"'))
    with pytest.raises(ProfileError, match=r"not UTF-8 text \(byte 0xFF at offset \d+\); save the file as UTF-8"):
        model.load(str(path))


def test_toml_nested_1000_deep_is_one_line(tmp_path):
    path = tmp_path / "p.toml"
    path.write_text("x = " + "[" * 1000 + "]" * 1000 + "\n" + GOOD)
    with pytest.raises(ProfileError, match="nested too deeply"):
        model.load(str(path))


def test_a_huge_file_is_refused_before_it_is_parsed(tmp_path):
    path = tmp_path / "p.toml"
    path.write_text(GOOD + "# " + "x" * model.MAX_FILE_BYTES + "\n")
    with pytest.raises(ProfileError, match="larger than 1024 KiB"):
        model.load(str(path))


@pytest.mark.parametrize("name, stem", [("x/../../../../../ESCAPED", "x_.._.._.._.._.._ESCAPED"), ("..", "profile"),
                                        ("a b\x00c", "a_b_c"), ("", "profile"), ("step", "step")])
def test_file_stem_is_one_safe_path_component(name, stem):
    assert model.file_stem(name) == stem
