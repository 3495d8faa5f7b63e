"""The configuration loader: names, types, finite numbers and value ranges, with the file named."""

from __future__ import annotations

import dataclasses
import re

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
        default = getattr(cls(), name)
        assert default is None or ok(default), key  # (None: not set, never checked)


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
    # accepted silently before (review): each ran with a meaningless value or failed without the file
    ("detection: {min_area_px: -3}", "detection.min_area_px: must be >= 1"),
    ("detection: {close_px: -1}", "detection.close_px: must be >= 0"),
    ("detection: {max_detections: 0}", "detection.max_detections: must be >= 1"),
    ("detection: {threshold: {tau_min: 0.5, tau_max: 0.1}}", "detection.threshold: tau_min must be below tau_max"),
    ("detection: {threshold: {method: foo}}", "detection.threshold.method: must be adaptive, fixed or falanga"),
    ("detection: {tracking: {birth_hits: 0}}", "detection.tracking.birth_hits: must be >= 1"),
    ("detection: {tracking: {death_misses: 0}}", "detection.tracking.death_misses: must be >= 1"),
    ("detection: {tracking: {gate_chi2: -1}}", "detection.tracking.gate_chi2: must be > 0"),
    ("detection: {scoring: {majority_fraction: 2}}", "detection.scoring.majority_fraction: must be in (0, 1]"),
    ("detection: {collision: {horizon_s: -1}}", "detection.collision.horizon_s: must be >= 0"),
    ("detection: {depth: {min_m: 20}}", "detection.depth: min_m must be below max_m"),
    ("compensation: {eta: -5}", "compensation.eta: must be > 0"),
    ("compensation: {batch_events: -5}", "compensation.batch_events: must be in [100, 2000000] events"),
    ("compensation: {window_ms: 9000}", "compensation.window_ms: must be in [0.1, 2000] ms"),
    ("compensation: {imu_mode: foo}", "compensation.imu_mode: must be mean10 or integrate"),
    ("compensation: {methods: [foo]}", "compensation.methods: must be one or more of"),
    ("compensation: {depth_min_m: 20}", "compensation: depth_min_m must be below depth_max_m"),
    ("detection: {depth: {mode_min_pixels: 0}}", "detection.depth.mode_min_pixels: must be >= 1"),
    ("sim: {depth_min_m: 30}", "sim: depth_min_m must be below depth_max_m"),
])
def test_bad_values_are_refused_naming_the_key_and_the_file(tmp_path, yaml_text, message):
    path = tmp_path / "c.yaml"
    path.write_text(yaml_text + "\n")
    with pytest.raises(InputError, match=re.escape(message)) as err:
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


def test_tau_may_be_pinned():
    """tau_min = tau_max pins the adaptive τ (refused by the first ordering rule)."""
    cfg = config.from_dict(Config, {"detection": {"threshold": {"tau_min": 0.2, "tau_max": 0.2}}})
    assert cfg.detection.threshold.tau_min == cfg.detection.threshold.tau_max == 0.2


def test_a_number_with_an_exponent_is_a_number(tmp_path):
    """`1e-3` is a string to YAML 1.1 (PyYAML): `expected a number, got '1e-3'` before."""
    path = tmp_path / "c.yaml"
    path.write_text("compensation: {window_ms: 5e0, depth_max_dt_ms: 2.5E1}\ndetection: {smoothing_sigma_px: 1e-1}\n")
    cfg = load_yaml(path)
    assert (cfg.compensation.window_ms, cfg.compensation.depth_max_dt_ms) == (5.0, 25.0)
    assert cfg.detection.smoothing_sigma_px == 0.1
    path.write_text("compensation: {window_ms: 1e}\n")
    with pytest.raises(InputError, match="expected a number"):
        load_yaml(path)


def test_command_line_io_options_replace_their_own_keys_and_the_camera_file_is_absolute(tmp_path, monkeypatch):
    """An io option on the command line replaced the config's whole io section (its camera file
    lost); a relative camera file did not reproduce the run from another folder."""
    from evproc.cli.common import with_io_options
    from evproc.config import IoConfig

    monkeypatch.chdir(tmp_path)
    io = with_io_options(IoConfig(camera_file="cam.yaml", events_topic="/ev"), IoConfig(polarity_inverted=True))
    assert io.polarity_inverted and io.events_topic == "/ev"
    assert io.camera_file == str(tmp_path / "cam.yaml")
    assert with_io_options(IoConfig(), IoConfig(imu_topic="/imu")) == IoConfig(imu_topic="/imu")


def test_a_key_given_twice_is_refused(tmp_path):
    path = tmp_path / "c.yaml"
    path.write_text("detection:\n  smoothing_sigma_px: 1\n  smoothing_sigma_px: 3\n")
    with pytest.raises(InputError, match="given twice"):
        load_yaml(path)
    path.write_text("compensation: {window_ms: 20}\ndetection: {smoothing_sigma_px: 1}\n")  # same key in two maps: fine
    assert load_yaml(path).compensation.window_ms == 20


def test_a_bad_imu_to_camera_or_broken_yaml_in_a_config_names_the_file_key_and_place(tmp_path):
    """`compensation.imu_to_camera: garbage` in a config file was refused only later, without the
    file or the key and as a usage error (exit 2); broken YAML said "while parsing a flow node"
    and not where (black-box test)."""
    from evproc.config import load_yaml
    from evproc.errors import InputError

    bad = tmp_path / "bad.yaml"
    bad.write_text("compensation: {imu_to_camera: garbage}\n")
    with pytest.raises(InputError, match=r"bad.yaml: config.compensation.imu_to_camera: must be identity, flu"):
        load_yaml(bad)
    from evproc.config import is_imu_to_camera
    from evproc.pipeline import IMU_TO_CAMERA_PRESETS

    assert all(is_imu_to_camera(name) for name in IMU_TO_CAMERA_PRESETS)  # the two lists agree
    for ok in ("flu", "Identity", "0.1, -0.2, 3"):
        bad.write_text(f"compensation: {{imu_to_camera: '{ok}'}}\n")
        assert load_yaml(bad).compensation.imu_to_camera == ok
    bad.write_text("compensation:\n  window_ms: [1\n")
    with pytest.raises(InputError, match=r"bad.yaml: configuration is not valid YAML at line 3, column 1: expected"):
        load_yaml(bad)
