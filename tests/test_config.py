import pytest

from edge_agent import config as config_mod
from edge_agent.config import ConfigError


def write(tmp_path, text):
    p = tmp_path / "agent.toml"
    p.write_text(text)
    return p


BASE = """
[store]
path = "data/x.db"
[source]
plugin = "scripted"
fps = 50
[detector]
plugin = "truth"
[estimator]
plugin = "truth"
[session]
subject = "P001"
trials = 5
"""


def test_valid_config_resolves_paths_relative_to_its_folder(tmp_path, host):
    cfg = config_mod.load(write(tmp_path, BASE), host)
    assert cfg.store_path == tmp_path / "data" / "x.db"
    assert cfg.source.options == {"fps": 50}
    assert cfg.session.trials == 5 and cfg.session.pre_roll_s == 1.0


@pytest.mark.parametrize("extra, message", [
    ("[bogus]\nx = 1\n", "unknown table [bogus]"),
    ("[kiosk]\nprot = 1\n", "[kiosk] unknown key 'prot'"),
    ("[kinematics]\nwrist_cutoff_hz = \"six\"\n", "[kinematics] wrist_cutoff_hz: expected float"),
    ("[[tracker]]\nplugin = \"nope\"\n", "unknown tracker 'nope' (available: "),
    ("[[tracker]]\nport = \"/dev/x\"\n", "[tracker[0]] needs plugin"),
    ("[log]\nlevel = \"LOUD\"\n", "[log] level"),
])
def test_bad_configs_name_the_key(tmp_path, host, extra, message):
    with pytest.raises(ConfigError) as err:
        config_mod.load(write(tmp_path, BASE + extra), host)
    assert message in str(err.value) and "agent.toml" in str(err.value)


def test_unknown_plugin_option_lists_known_ones(tmp_path, host):
    with pytest.raises(ConfigError, match=r"\[source\] unknown key 'fsp' for 'scripted' \(known: drop_seqs, fail_open, fps"):
        config_mod.load(write(tmp_path, BASE.replace("fps = 50", "fsp = 50")), host)


def test_wrong_option_type(tmp_path, host):
    with pytest.raises(ConfigError, match=r"\[source\] fps: expected float, got str"):
        config_mod.load(write(tmp_path, BASE.replace("fps = 50", 'fps = "fast"')), host)


def test_an_enumerated_option_lists_its_choices(tmp_path, host):
    text = BASE.replace('[detector]\nplugin = "truth"', '[detector]\nplugin = "truth"\nmode = "fast"')
    with pytest.raises(ConfigError, match=r"\[detector\] mode must be one of 'exact', 'rough', not 'fast'"):
        config_mod.load(write(tmp_path, text), host)


def test_bool_is_not_an_int(tmp_path, host):
    with pytest.raises(ConfigError, match="trials: expected int, got bool"):
        config_mod.load(write(tmp_path, BASE.replace("trials = 5", "trials = true")), host)


def test_unknown_source_lists_available(tmp_path, host):
    with pytest.raises(ConfigError, match=r"unknown source 'webcam' \(available: .*scripted"):
        config_mod.load(write(tmp_path, BASE.replace('plugin = "scripted"', 'plugin = "webcam"')), host)


def test_incompatible_detector_estimator_pair_names_both(tmp_path, host):
    text = BASE.replace('[estimator]\nplugin = "truth"', '[estimator]\nplugin = "needs-world"')
    with pytest.raises(ConfigError, match="estimator 'needs-world' needs world_landmarks, which detector 'truth'"):
        config_mod.load(write(tmp_path, text), host)


def test_invalid_toml_and_missing_file(tmp_path, host):
    with pytest.raises(ConfigError, match="invalid TOML"):
        config_mod.load(write(tmp_path, "[store\n"), host)
    with pytest.raises(ConfigError, match="cannot read config"):
        config_mod.load(tmp_path / "missing.toml", host)


def test_a_config_that_is_not_utf8_names_the_line(tmp_path, host):
    """It was a UnicodeDecodeError traceback with exit 1, which the unit restarts forever."""
    path = tmp_path / "agent.toml"
    path.write_bytes(BASE.encode() + b'[session]\nsubject = "Jos\xe9"\n')
    line = BASE.count("\n") + 2
    with pytest.raises(ConfigError, match=rf"agent.toml line {line}: not UTF-8 text \(byte 0xE9\)"):
        config_mod.load(path, host)
    path.write_bytes(b"\xef\xbb\xbf" + BASE.encode())  # a byte-order mark is fine
    assert config_mod.load(path, host).store_path.name


def test_tracker_table_instead_of_array(tmp_path, host):
    with pytest.raises(ConfigError, match=r"write \[\[tracker\]\]"):
        config_mod.load(write(tmp_path, BASE + '[tracker]\nplugin = "scripted-em"\n'), host)


def test_negative_duration_rejected(tmp_path, host):
    with pytest.raises(ConfigError, match="trial_duration_s must be above 0"):
        config_mod.load(write(tmp_path, BASE + "trial_duration_s = -1\n"), host)


@pytest.mark.parametrize("table, line", [
    ("kinematics", "filter_order = -1"),
    ("kinematics", "filter_order = 0"),
    ("kinematics", "wrist_cutoff_hz = 0.0"),
    ("kinematics", "digit_cutoff_hz = -10.0"),
    ("kinematics", "sparc_cutoff_hz = inf"),
    ("kinematics", "wrist_cutoff_hz = 1e9"),
    ("kinematics", "max_gap_s = -0.1"),
    ("kinematics", "max_gap_s = nan"),
    ("kinematics", "onset_speed_mm_s = 0"),
    ("kinematics", "onset_hold_s = nan"),
    ("session", "trial_duration_s = nan"),
    ("session", "trial_duration_s = inf"),
    ("session", "trial_duration_s = 0"),
    ("session", "pre_roll_s = inf"),
    ("session", "pre_roll_s = 1e300"),
    ("session", "pre_roll_s = -nan"),
])
def test_numbers_out_of_range_are_config_errors_naming_the_key(tmp_path, host, table, line):
    """Each would pass the type check and fail mid-recording (scipy, int(), SQLite)."""
    key = line.split(" =")[0]
    text = BASE + f"[{table}]\n{line}\n" if table == "kinematics" else BASE + line + "\n"
    with pytest.raises(ConfigError, match=rf"agent.toml: \[{table}\] {key} must be "):
        config_mod.load(write(tmp_path, text), host)


def test_numbers_at_the_ends_of_their_ranges_are_accepted(tmp_path, host):
    text = BASE + "pre_roll_s = 0\ntrial_duration_s = 3600\n" + \
        "[kinematics]\nfilter_order = 1\nmax_gap_s = 0\nonset_hold_s = 0\nwrist_cutoff_hz = 500\n"
    cfg = config_mod.load(write(tmp_path, text), host)
    assert (cfg.session.pre_roll_s, cfg.kinematics.filter_order, cfg.kinematics.max_gap_s) == (0, 1, 0)


def test_the_stored_snapshot_says_where_relative_paths_were_relative_to(tmp_path, host):
    """A session's config kept `calibration = "camera.json"` and nothing named its folder."""
    etc = tmp_path / "etc"
    etc.mkdir()
    cfg = config_mod.load(write(etc, BASE), host)
    snap = cfg.snapshot()
    assert snap["config_source"] == {"file": str((etc / "agent.toml").resolve()),
                                     "dir": str(etc.resolve())}
    assert snap["store"]["path"] == str(cfg.store_path)
