"""The systemd files, checked by systemd's own tools (systemd-analyze, systemd-sysusers).

CI's ``.ci/run`` installs Debian's systemd package when ``systemd-analyze`` is missing;
these tests need no running systemd.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
UNIT = ROOT / "systemd" / "daqd.service"
SYSUSERS = ROOT / "systemd" / "daqd.sysusers.conf"
DOC = ROOT / "docs" / "systemd.md"
INSTALLED_DAQD = "/opt/daqd/venv/bin/daqd"
MAX_EXPOSURE = 2.5

#: The one complaint `verify` may make on a machine without the install.
ALLOWED = re.compile(rf"^daqd\.service: Command {re.escape(INSTALLED_DAQD)} is not executable: "
                     r"No such file or directory$")
#: Where systemd looks for a command given without a path (ExecReload=kill ...).
SYSTEMD_PATH = "/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin"
#: A slim container may lack procps' kill, which every controller has: then that
#: complaint is the machine's, not the unit's.
NO_KILL = (re.compile(r"^daqd\.service: Command kill is not executable: No such file or directory$")
           if shutil.which("kill", path=SYSTEMD_PATH) is None else None)


def unexpected(lines: list[str], allowed: list[re.Pattern]) -> list[str]:
    patterns = [p for p in (*allowed, NO_KILL) if p is not None]
    return [line for line in lines if not any(p.match(line) for p in patterns)]

analyze = shutil.which("systemd-analyze")
needs_analyze = pytest.mark.skipif(analyze is None, reason="systemd-analyze not installed "
                                   "(.ci/run installs Debian's systemd package)")


def run_analyze(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([analyze, *args], capture_output=True, text=True, timeout=120)


def complaints(result: subprocess.CompletedProcess) -> list[str]:
    return [line for line in (result.stdout + result.stderr).splitlines() if line.strip()]


def unit_with_execstart(tmp_path: Path, executable: str) -> Path:
    """A copy of the unit whose ExecStart runs ``executable`` (same arguments)."""
    text = UNIT.read_text()
    assert text.count(f"ExecStart={INSTALLED_DAQD} ") == 1
    copy = tmp_path / "daqd.service"
    copy.write_text(text.replace(f"ExecStart={INSTALLED_DAQD} ", f"ExecStart={executable} "))
    return copy


@needs_analyze
def test_verify_complains_only_about_the_missing_install():
    result = run_analyze("verify", str(UNIT))
    lines = complaints(result)
    assert unexpected(lines, [ALLOWED]) == [], "systemd-analyze verify:\n" + "\n".join(lines)
    if Path(INSTALLED_DAQD).exists() and NO_KILL is None:    # a controller: silent
        assert lines == [] and result.returncode == 0


@needs_analyze
def test_verify_is_silent_when_daqd_exists(tmp_path):
    # the same unit pointing at this checkout's daqd: no complaint at all
    daqd = Path(sys.executable).with_name("daqd")
    assert daqd.exists(), f"{daqd}: the project is not installed in this environment"
    result = run_analyze("verify", str(unit_with_execstart(tmp_path, str(daqd))))
    assert unexpected(complaints(result), []) == []
    assert NO_KILL is not None or result.returncode == 0


@needs_analyze
def test_verify_catches_a_broken_unit(tmp_path):
    # the parser above must see real problems: a misspelt directive is one
    daqd = Path(sys.executable).with_name("daqd")
    broken = unit_with_execstart(tmp_path, str(daqd))
    broken.write_text(broken.read_text().replace("ProtectHome=yes", "ProtectHome=yes\nProtectHom=yes"))
    assert any("ProtectHom" in line for line in complaints(run_analyze("verify", str(broken))))


def exposure(unit: Path) -> float:
    result = run_analyze("security", "--offline=true", str(unit))
    m = re.search(r"Overall exposure level for \S+: (\d+\.\d)", result.stdout)
    assert m, f"no exposure level in:\n{result.stdout}{result.stderr}"
    return float(m.group(1))


@needs_analyze
def test_security_exposure_is_low_and_recorded_in_docs():
    score = exposure(UNIT)
    assert score <= MAX_EXPOSURE
    recorded = re.findall(r"exposure level for daqd\.service: (\d+\.\d)", DOC.read_text())
    assert recorded, f"{DOC}: the systemd-analyze security score is not recorded"
    assert {float(r) for r in recorded} == {score}, (
        f"{DOC} records {recorded}, systemd-analyze says {score}: update the docs")


@needs_analyze
def test_serial_only_drop_in_verifies_and_lowers_the_score(tmp_path):
    daqd = Path(sys.executable).with_name("daqd")
    unit = unit_with_execstart(tmp_path, str(daqd))
    (tmp_path / "daqd.service.d").mkdir()
    shutil.copy(ROOT / "systemd" / "serial-only.conf", tmp_path / "daqd.service.d")
    assert unexpected(complaints(run_analyze("verify", str(unit))), []) == []
    score = exposure(unit)
    assert score < exposure(UNIT)
    recorded = re.findall(r"exposure level for daqd\.service with serial-only\.conf: (\d+\.\d)",
                          DOC.read_text())
    assert [float(r) for r in recorded] == [score], f"{DOC}: record {score} for serial-only.conf"


@needs_analyze
def test_security_checks_the_hardening_items(tmp_path):
    # the score reacts to the unit: dropping the sandbox raises it far above the limit
    daqd = Path(sys.executable).with_name("daqd")
    bare = unit_with_execstart(tmp_path, str(daqd))
    kept = [line for line in bare.read_text().splitlines()
            if not line.startswith(("Protect", "Private", "Restrict", "SystemCall", "Capability",
                                    "NoNewPrivileges", "MemoryDeny", "LockPersonality",
                                    "DevicePolicy", "DeviceAllow", "IPAddress", "User=",
                                    "Group=", "UMask"))]
    bare.write_text("\n".join(kept) + "\n")
    assert exposure(bare) > 5.0 > MAX_EXPOSURE


systemctl = shutil.which("systemctl")


@pytest.mark.skipif(systemctl is None, reason="systemctl not installed")
def test_enable_starts_it_at_boot(tmp_path):
    # `systemctl enable` needs an [Install] section; offline on a root directory it
    # makes the same multi-user.target.wants link it makes on a controller
    units = tmp_path / "etc" / "systemd" / "system"
    units.mkdir(parents=True)
    shutil.copy(UNIT, units / "daqd.service")
    result = subprocess.run([systemctl, f"--root={tmp_path}", "enable", "daqd.service"],
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    assert "no installation config" not in result.stdout + result.stderr
    link = units / "multi-user.target.wants" / "daqd.service"
    assert os.readlink(link) == "/etc/systemd/system/daqd.service"


sysusers = shutil.which("systemd-sysusers")


@pytest.mark.skipif(sysusers is None, reason="systemd-sysusers not installed")
def test_sysusers_creates_a_system_user_and_group(tmp_path):
    (tmp_path / "etc").mkdir()
    for name in ("passwd", "group", "shadow", "gshadow"):
        (tmp_path / "etc" / name).write_text("")
    result = subprocess.run([sysusers, f"--root={tmp_path}", str(SYSUSERS)],
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    passwd = (tmp_path / "etc" / "passwd").read_text().splitlines()
    group = (tmp_path / "etc" / "group").read_text().splitlines()
    assert len(passwd) == 1 and len(group) == 1
    name, _, uid, gid, _, home, shell = passwd[0].split(":")
    gname, _, ggid, _ = group[0].split(":")
    assert (name, gname, home) == ("daqd", "daqd", "/var/lib/daqd")
    assert gid == ggid and int(uid) < 1000, "not a system account"
    assert shell.endswith("nologin")


def unit_values(key: str) -> list[str]:
    return re.findall(rf"^{key}=(.*)$", UNIT.read_text(), re.M)


def test_unit_directories_are_the_daemons_defaults():
    # what systemd creates and unlocks is where daqd and daqctl look by default
    from daq.config import DEFAULT_CONFIG, DEFAULT_RUNTIME_DIR, DEFAULT_STATE_DIR, load_config

    assert unit_values("StateDirectory") == [DEFAULT_STATE_DIR.name]
    assert DEFAULT_STATE_DIR.parent == Path("/var/lib")
    assert unit_values("RuntimeDirectory") == [DEFAULT_RUNTIME_DIR.name]
    assert DEFAULT_RUNTIME_DIR.parent == Path("/run")
    assert unit_values("ConfigurationDirectory") == [DEFAULT_CONFIG.parent.name]
    assert unit_values("ExecStart") == [f"{INSTALLED_DAQD} --config {DEFAULT_CONFIG}"]
    example = load_config(ROOT / "examples" / "daqd.toml")       # what install.sh installs
    assert (example.paths.state_dir, example.paths.runtime_dir) == (DEFAULT_STATE_DIR,
                                                                    DEFAULT_RUNTIME_DIR)
    # the control socket is reachable by the group only: directory 0750, socket 0660
    assert unit_values("RuntimeDirectoryMode") == ["0750"]
    assert example.control.socket_mode & 0o007 == 0


@pytest.mark.slow
@pytest.mark.skipif(sysusers is None, reason="systemd-sysusers not installed")
def test_install_script_stages_the_layout_the_unit_expects(tmp_path):
    # DESTDIR staging: venv, user, unit, configuration; PIP_NO_DEPS keeps it to our package
    root = tmp_path / "root"
    env = dict(os.environ, DESTDIR=str(root), PIP_NO_DEPS="1", PYTHON=sys.executable)
    result = subprocess.run(["bash", str(ROOT / "systemd" / "install.sh")], env=env,
                            capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stdout + result.stderr
    daqd = root / INSTALLED_DAQD.lstrip("/")
    assert daqd.is_file() and os.access(daqd, os.X_OK), "ExecStart= would not find daqd"
    assert (root / "etc/systemd/system/daqd.service").read_text() == UNIT.read_text()
    assert (root / "etc/sysusers.d/daqd.conf").read_text() == SYSUSERS.read_text()
    assert (root / "etc/passwd").read_text().startswith("daqd:x:")
    assert (root / "etc/daqd/daqd.toml").read_text() == (ROOT / "examples/daqd.toml").read_text()
    assert (root / "opt/daqd/share/doc/systemd.md").is_file()       # the unit's Documentation=
    assert os.readlink(root / "usr/local/bin/daqctl") == "/opt/daqd/venv/bin/daqctl"
    assert (root / "opt/daqd/venv/bin/daqctl").is_file()
    if systemctl is not None:                                        # enabled for boot
        assert (root / "etc/systemd/system/multi-user.target.wants/daqd.service").is_symlink()
    # a second run keeps the configuration an operator edited
    (root / "etc/daqd/daqd.toml").write_text('[driver]\nname = "serial"\nport = "/dev/ttyUSB0"\n')
    assert not (root / "etc/systemd/system/daqd.service.d").exists()
    again = subprocess.run(["bash", str(ROOT / "systemd" / "install.sh"), "--serial-only"],
                           env=env, capture_output=True, text=True, timeout=300)
    assert again.returncode == 0, again.stderr
    assert "ttyUSB0" in (root / "etc/daqd/daqd.toml").read_text()
    drop_in = root / "etc/systemd/system/daqd.service.d/serial-only.conf"
    assert drop_in.read_text() == (ROOT / "systemd" / "serial-only.conf").read_text()


BRIDGE_UNIT = ROOT / "systemd" / "daqd-foxglove.service"


@needs_analyze
def test_the_foxglove_bridge_unit_verifies_beside_daqd_and_allows_loopback_only(tmp_path):
    """daqd-foxglove.service with its commands installed (this venv's) and daqd.service
    beside it (BindsTo=): systemd-analyze has nothing to say, and its exposure is low."""
    venv = Path(sys.executable).parent
    bridge = tmp_path / "daqd-foxglove.service"
    bridge.write_text(BRIDGE_UNIT.read_text().replace("/opt/daqd/venv/bin/", f"{venv}/"))
    unit_with_execstart(tmp_path, str(venv / "daqd"))             # daqd.service beside it
    assert complaints(run_analyze("verify", str(bridge))) == []
    text = BRIDGE_UNIT.read_text()
    assert "IPAddressDeny=any\nIPAddressAllow=localhost\n" in text
    score = exposure(bridge)
    assert score <= MAX_EXPOSURE
    recorded = re.findall(r"exposure level for daqd-foxglove\.service: (\d+\.\d)",
                          DOC.read_text())
    assert {float(r) for r in recorded} == {score}, (
        f"{DOC} records {recorded}, systemd-analyze says {score}: update the docs")
