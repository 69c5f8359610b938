"""The unit's seccomp sandbox, built the way systemd 252 builds it, for a process that
is not started by systemd (tests/test_systemd_sandbox.py, bench/bench_caljob_jitter.py).

No systemd runs here, so this module rebuilds the kernel-enforced part of
``daqd.service`` with libseccomp (the library systemd itself uses); what it covers is
listed in tests/test_systemd_sandbox.py. It is not a test module and needs no pytest:
it runs in the sandboxed process before exec.

Run as a script it is the launcher, ``python tests/sandbox.py POLICY.json PROGRAM
ARGS...`` (installs the filters and execs PROGRAM), or prints the policy a unit file
asks for, ``python tests/sandbox.py --policy-of UNIT`` (JSON; exit 1 when it cannot be
built here, e.g. without systemd-analyze).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import errno
import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

UNIT = Path(__file__).resolve().parents[1] / "systemd" / "daqd.service"
ANALYZE = shutil.which("systemd-analyze")


SCMP_ACT_ALLOW = 0x7FFF0000
SCMP_CMP_EQ, SCMP_CMP_MASKED_EQ = 4, 7
PROT_WRITE, PROT_EXEC, SHM_EXEC = 0x2, 0x4, 0o100000
PR_SET_NO_NEW_PRIVS = 38
AF_NAMES = {"AF_UNIX": 1, "AF_INET": 2, "AF_INET6": 10, "AF_NETLINK": 16, "AF_PACKET": 17,
            "AF_CAN": 29, "AF_BLUETOOTH": 31}
AF_MAX = 46


def scmp_act_errno(code: int) -> int:
    return 0x00050000 | (code & 0xFFFF)


class ArgCmp(ctypes.Structure):
    _fields_ = [("arg", ctypes.c_uint), ("op", ctypes.c_int),
                ("datum_a", ctypes.c_uint64), ("datum_b", ctypes.c_uint64)]


class Seccomp:
    """One libseccomp filter context (a thin ctypes binding)."""

    lib = None

    def __init__(self, default_action: int) -> None:
        if Seccomp.lib is None:
            lib = ctypes.CDLL(ctypes.util.find_library("seccomp") or "libseccomp.so.2",
                              use_errno=True)
            lib.seccomp_init.restype = ctypes.c_void_p
            lib.seccomp_init.argtypes = [ctypes.c_uint32]
            lib.seccomp_syscall_resolve_name.argtypes = [ctypes.c_char_p]
            lib.seccomp_rule_add_array.argtypes = [ctypes.c_void_p, ctypes.c_uint32, ctypes.c_int,
                                                   ctypes.c_uint, ctypes.POINTER(ArgCmp)]
            lib.seccomp_load.argtypes = [ctypes.c_void_p]
            Seccomp.lib = lib
        self.ctx = self.lib.seccomp_init(default_action)
        if not self.ctx:
            raise OSError("seccomp_init failed")

    def nr(self, name: str) -> int:
        return self.lib.seccomp_syscall_resolve_name(name.encode())

    def rule(self, action: int, name: str, *cmps: tuple[int, int, int, int]) -> None:
        nr = self.nr(name)
        if nr < 0:                      # not a system call on this architecture
            return
        arr = (ArgCmp * max(1, len(cmps)))(*[ArgCmp(*c) for c in cmps])
        rc = self.lib.seccomp_rule_add_array(self.ctx, action, nr, len(cmps), arr)
        if rc < 0:
            raise OSError(-rc, f"seccomp_rule_add({name}): {os.strerror(-rc)}")

    def load(self) -> None:
        rc = self.lib.seccomp_load(self.ctx)
        if rc < 0:
            raise OSError(-rc, f"seccomp_load: {os.strerror(-rc)}")


CLONE_NEWNS, MS_REC, MS_BIND, MS_PRIVATE = 0x00020000, 0x4000, 0x1000, 1 << 18
SYS_MOUNT_SETATTR, MOUNT_ATTR_RDONLY = 442, 0x1      # the same number on x86_64 and arm64
API_FILESYSTEMS = ("/dev", "/proc", "/sys")            # left alone by ProtectSystem=strict


class MountAttr(ctypes.Structure):
    _fields_ = [("attr_set", ctypes.c_uint64), ("attr_clr", ctypes.c_uint64),
                ("propagation", ctypes.c_uint64), ("userns_fd", ctypes.c_uint64)]


def mount_points() -> list[str]:
    """This namespace's mount points, from /proc/self/mountinfo (octal escapes undone)."""
    points = []
    for line in Path("/proc/self/mountinfo").read_text().splitlines():
        raw = line.split()[4]
        points.append(re.sub(r"\\([0-7]{3})", lambda m: chr(int(m.group(1), 8)), raw))
    return points


def protect_system_strict(writable: list[str]) -> None:
    """``ProtectSystem=strict`` plus ``ReadWritePaths=writable`` in a new mount namespace:
    every mount read-only except the API file systems, then each writable path bound
    onto itself and made writable again (what StateDirectory=/RuntimeDirectory= get)."""
    libc = ctypes.CDLL(None, use_errno=True)

    def check(rc: int, what: str) -> None:
        if rc != 0:
            raise OSError(ctypes.get_errno(), f"{what}: {os.strerror(ctypes.get_errno())}")

    def setattr_(path: str, attr_set: int, attr_clr: int) -> None:
        attr = MountAttr(attr_set, attr_clr, 0, 0)
        check(libc.syscall(SYS_MOUNT_SETATTR, -100, path.encode(), 0, ctypes.byref(attr),
                           ctypes.sizeof(attr)), f"mount_setattr({path})")

    check(libc.unshare(CLONE_NEWNS), "unshare(CLONE_NEWNS)")
    check(libc.mount(b"none", b"/", None, MS_REC | MS_PRIVATE, None), "mount --make-rprivate /")
    for mp in mount_points():
        if not any(mp == a or mp.startswith(a + "/") for a in API_FILESYSTEMS):
            setattr_(mp, MOUNT_ATTR_RDONLY, 0)
    for path in writable:
        check(libc.mount(path.encode(), path.encode(), None, MS_BIND, None), f"bind {path}")
        setattr_(path, 0, MOUNT_ATTR_RDONLY)


def enter_sandbox(policy: dict) -> None:
    """Install the filters described by ``policy`` in this process (irreversible)."""
    if policy.get("writable") is not None:
        protect_system_strict(policy["writable"])
    os.umask(policy["umask"])
    libc = ctypes.CDLL(None, use_errno=True)
    if libc.prctl(PR_SET_NO_NEW_PRIVS, 1, 0, 0, 0) != 0:
        raise OSError(ctypes.get_errno(), "prctl(PR_SET_NO_NEW_PRIVS)")
    allow = Seccomp(scmp_act_errno(policy["errno"]))
    for name in policy["syscalls"]:
        allow.rule(SCMP_ACT_ALLOW, name)
    mdwe = Seccomp(SCMP_ACT_ALLOW)
    eperm = scmp_act_errno(errno.EPERM)
    wx = PROT_WRITE | PROT_EXEC
    mdwe.rule(eperm, "mmap", (2, SCMP_CMP_MASKED_EQ, wx, wx))
    mdwe.rule(eperm, "mmap2", (2, SCMP_CMP_MASKED_EQ, wx, wx))
    mdwe.rule(eperm, "mprotect", (2, SCMP_CMP_MASKED_EQ, PROT_EXEC, PROT_EXEC))
    mdwe.rule(eperm, "pkey_mprotect", (2, SCMP_CMP_MASKED_EQ, PROT_EXEC, PROT_EXEC))
    mdwe.rule(eperm, "shmat", (2, SCMP_CMP_MASKED_EQ, SHM_EXEC, SHM_EXEC))
    families = Seccomp(SCMP_ACT_ALLOW)
    for family in range(AF_MAX):
        if family not in policy["families"]:
            families.rule(scmp_act_errno(errno.EAFNOSUPPORT), "socket",
                          (0, SCMP_CMP_EQ, family, 0))
    for f in (families, mdwe, allow):       # the allow list last: it does not allow seccomp()
        f.load()


def unit_settings(unit: Path = UNIT) -> dict[str, list[str]]:
    """The unit's [Service] assignments, each key with its values in order."""
    out: dict[str, list[str]] = {}
    for line in unit.read_text().splitlines():
        m = re.match(r"^([A-Za-z]+)=(.*)$", line.strip())
        if m:
            out.setdefault(m.group(1), []).append(m.group(2))
    return out


def syscall_groups() -> dict[str, list[str]]:
    """Every ``@group`` systemd knows, with its members (names or nested groups)."""
    text = subprocess.run([ANALYZE or "systemd-analyze", "syscall-filter"], capture_output=True, text=True,
                          check=True, timeout=60).stdout
    groups: dict[str, list[str]] = {}
    current = None
    for line in text.splitlines():
        if line.startswith("@"):
            current = groups.setdefault(line.strip(), [])
        elif line.startswith("    ") and not line.strip().startswith("#") and current is not None:
            current.append(line.strip())
        elif line.startswith("#"):
            current = None
    return groups


def expand(item: str, groups: dict[str, list[str]]) -> set[str]:
    if not item.startswith("@"):
        return {item}
    return set().union(*(expand(m, groups) for m in groups[item]))


def policy_from_unit(unit: Path = UNIT) -> dict:
    """The allow list, errno, address families and umask ``unit`` asks for."""
    s = unit_settings(unit)
    groups = syscall_groups()
    allowed: set[str] | None = None
    for value in s["SystemCallFilter"]:
        deny = value.startswith("~")
        items = set().union(*(expand(i, groups) for i in value.lstrip("~").split()))
        if deny:
            assert allowed is not None, "a deny list without an allow list"
            allowed -= items
        else:
            allowed = items if allowed is None else allowed | items
    assert s["SystemCallErrorNumber"] == ["EPERM"]
    assert s["MemoryDenyWriteExecute"] == ["yes"] and s["NoNewPrivileges"] == ["yes"]
    families = [AF_NAMES[f] for f in s["RestrictAddressFamilies"][0].split()]
    return {"syscalls": sorted(allowed), "errno": errno.EPERM, "families": families,
            "umask": int(s["UMask"][0], 8)}


if __name__ == "__main__":
    if sys.argv[1] == "--policy-of":
        print(json.dumps(policy_from_unit(Path(sys.argv[2]))))
    else:
        enter_sandbox(json.loads(Path(sys.argv[1]).read_text()))
        os.execv(sys.argv[2], sys.argv[2:])
