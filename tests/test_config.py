"""The configuration loader: names, types, finite numbers and value ranges, with the file named."""

from __future__ import annotations

import dataclasses

import pytest

from evproc import config
from evproc.config import Config, load_yaml
from evproc.errors import InputError


def _classes() -> dict[str, type]:
    out: dict[str, type] = {}

    def walk(cls: type) -> None:
        out[cls.__name__] = cls
        for f in dataclasses.fields(cls):
            default = f.default_factory() if f.default_factory is not dataclasses.MISSING else f.default  # type: ignore[misc]
            if dataclasses.is_dataclass(default):
                walk(type(default))

    walk(Config)
    return out


def test_every_range_rule_names_a_field_and_accepts_its_default():
    classes = _classes()
    for key, (_text, ok) in config._RANGES.items():
        cls_name, name = key.split(".")
        cls = classes[cls_name]
        assert name in {f.name for f in dataclasses.fields(cls)}, key
        assert ok(getattr(cls(), name)), key


@pytest.mark.parametrize(("yaml_text", "message"), [
    ("compensation: {window_ms: .nan}", "compensation.window_ms: expected a finite number"),
    ("compensation: {depth_max_dt_ms: .inf}", "compensation.depth_max_dt_ms: expected a finite number"),
    ("detection: {smoothing_sigma_px: 100000}", "detection.smoothing_sigma_px: must be in [0, 20] px"),
    ("detection: {depth: {bin_m: 0}}", "detection.depth.bin_m: must be > 0"),
    ("planning: {uav: {dt_s: -0.01}}", "planning.uav.dt_s: must be > 0"),
    ("sim: {events_period_s: -1}", "sim.events_period_s: must be > 0"),
    ("sim: {imu_rate_hz: 0}", "sim.imu_rate_hz: must be > 0"),
    ("compensation: {imu_mean_samples: 0}", "compensation.imu_mean_samples: must be >= 1"),
    ("planning: {uav: {tau_s: 0}}", "planning.uav.tau_s: must be > 0"),
    ("planning: {scenario: {pos_noise_m: -1}}", "planning.scenario.pos_noise_m: must be >= 0"),
    ("planning: {apf: {horizon_s: -2}}", "planning.apf.horizon_s: must be >= 0"),
    ("detection: {depth_cue: {baseline_ms: 0}}", "detection.depth_cue.baseline_ms: must be > 0"),
    ("detection: {depth_cue: {max_regions: 0}}", "detection.depth_cue.max_regions: must be >= 1"),
    ("detection: {depth_cue: {min_filter_px: 4}}", "detection.depth_cue.min_filter_px: must be odd"),
])
def test_bad_values_are_refused_naming_the_key_and_the_file(tmp_path, yaml_text, message):
    path = tmp_path / "c.yaml"
    path.write_text(yaml_text + "\n")
    with pytest.raises(InputError, match=message.replace("[", r"\[").replace("]", r"\]")) as err:
        load_yaml(path)
    assert err.value.path == str(path) or str(err.value.path) == str(path)


def test_a_binary_config_file_is_an_input_error(tmp_path):
    path = tmp_path / "c.yaml"
    path.write_bytes(b"\xff\xfe\x00binary")
    with pytest.raises(InputError, match="not a text file"):
        load_yaml(path)


def test_good_values_load():
    cfg = config.from_dict(Config, {"detection": {"smoothing_sigma_px": 0}, "compensation": {"window_ms": 30}})
    assert cfg.detection.smoothing_sigma_px == 0 and cfg.compensation.window_ms == 30


def test_a_key_given_twice_is_refused(tmp_path):
    path = tmp_path / "c.yaml"
    path.write_text("detection:\n  smoothing_sigma_px: 1\n  smoothing_sigma_px: 3\n")
    with pytest.raises(InputError, match="given twice"):
        load_yaml(path)
    path.write_text("compensation: {window_ms: 20}\ndetection: {smoothing_sigma_px: 1}\n")  # same key in two maps: fine
    assert load_yaml(path).compensation.window_ms == 20
