"""daqd configuration: defaults, relative paths, and refusals that name the key."""

from __future__ import annotations

from pathlib import Path

import pytest

from daq.config import ConfigError, load_config, parse_config

ROOT = Path(__file__).resolve().parents[1]


def test_defaults_and_relative_paths(tmp_path):
    cfg = tmp_path / "d.toml"
    cfg.write_text('[paths]\nstate_dir = "st"\n[robot]\nid = "arm-2"\nmodel = "m.toml"\n')
    c = load_config(cfg)
    assert c.paths.state_dir == tmp_path / "st"
    assert c.paths.socket_path == Path("/run/daqd/daqd.sock")
    assert c.robot.id == "arm-2" and c.robot.model == tmp_path / "m.toml"
    # a chunk (and its fsync) every 0.75 s: fewer wake-ups and larger derivation batches
    # than 0.5 s, and still under the 1 s a kill -9 may cost, with room for the wake-up
    assert c.session.chunk_seconds == 0.75 and c.session.fsync == "chunk"
    assert c.control.socket_mode == 0o660
    assert c.text.startswith("[paths]")
    assert parse_config({}).driver == {"name": "sim"}


def test_the_annotated_example_is_valid():
    c = load_config(ROOT / "examples" / "daqd.toml")
    assert c.driver["name"] == "sim"
    assert c.session.chunk_seconds <= 1.0


@pytest.mark.parametrize("text, needle", [
    ("[bogus]\n", "unknown key bogus"),
    ("[session]\nchunk_secs = 1\n", "unknown key session.chunk_secs"),
    ("[session]\nchunk_seconds = 0\n", "session.chunk_seconds: expected a number in [0.05, 10]"),
    ("[session]\nchunk_seconds = true\n", "session.chunk_seconds: expected a number"),
    ("[session]\nchunk_size_kb = 1.5\n", "session.chunk_size_kb: expected an integer"),
    ("[session]\nfsync = \"sometimes\"\n", "session.fsync: expected one of 'chunk', 'close'"),
    ("[session]\nsplit_size_mb = -1\n", "session.split_size_mb"),
    ("[control]\nsocket_mode = \"0666\"\n", "control.socket_mode: must not give others access"),
    ("[control]\nsocket_mode = 432\n", "control.socket_mode: expected an octal string"),
    ("[control]\nmax_request_bytes = 10\n", "control.max_request_bytes"),
    ("[robot]\nid = 3\n", "robot.id: expected a string"),
    ("[robot]\noperator = \"a\\nb\"\n", "robot.operator"),
    ("robot = 1\n", "key robot: expected a table"),
    ("[paths]\nstate = \"x\"\n", "unknown key paths.state"),
    ("[paths]\nstate_dir = 1\n", "paths.state_dir: expected a path string"),
    ("driver = \"sim\"\n", "key driver: expected a table"),
    ("[session\n", "not valid TOML"),
])
def test_bad_configuration_is_refused_naming_file_and_key(tmp_path, text, needle):
    cfg = tmp_path / "daqd.toml"
    cfg.write_text(text)
    with pytest.raises(ConfigError) as err:
        load_config(cfg)
    assert needle in str(err.value) and str(cfg) in str(err.value)


def test_missing_file_is_one_line(tmp_path):
    with pytest.raises(ConfigError, match="cannot read configuration"):
        load_config(tmp_path / "none.toml")
