#!/usr/bin/env bash
# Install daqd on a robot controller as a systemd service (see docs/systemd.md).
#
#   sudo systemd/install.sh [--source PATH] [--add-user USER] [--serial-only] [--no-start]
#
# --source PATH   what to pip-install into the venv: this checkout (default) or a wheel
# --add-user USER put USER in the group daqd so that they may use daqctl
# --serial-only   also install the serial-only.conf drop-in (no host network, no CAN)
# --no-start      install and enable, but do not start now
#
# DESTDIR=/some/root stages everything under that root instead (packaging, tests):
# users come from `systemd-sysusers --root`, and systemctl is not called.
set -euo pipefail

here="$(cd "$(dirname "$0")" && pwd)"
source_path="$(dirname "$here")"
add_user=""
serial_only=0
start=1
while [ $# -gt 0 ]; do
    case "$1" in
        --source) source_path="$2"; shift 2 ;;
        --add-user) add_user="$2"; shift 2 ;;
        --serial-only) serial_only=1; shift ;;
        --no-start) start=0; shift ;;
        -h|--help) sed -n '2,13p' "$0"; exit 0 ;;
        *) echo "install.sh: unknown argument $1 (see --help)" >&2; exit 2 ;;
    esac
done

root="${DESTDIR:-}"
prefix="$root/opt/daqd"
python="${PYTHON:-python3}"

if [ -z "$root" ] && [ "$(id -u)" -ne 0 ]; then
    echo "install.sh: run as root (or set DESTDIR to stage into a directory)" >&2
    exit 1
fi

# 1. the virtual environment; bytecode compiled now, since /opt is read-only to the service
if [ ! -x "$prefix/venv/bin/python" ]; then
    "$python" -m venv "$prefix/venv"
fi
"$prefix/venv/bin/pip" install --quiet --upgrade "$source_path"
"$prefix/venv/bin/python" -m compileall -q "$prefix/venv/lib" >/dev/null || true

# daqctl on everyone's PATH (daqd itself is only ever started by systemd)
install -d -m 0755 "$root/usr/local/bin"
ln -sfn /opt/daqd/venv/bin/daqctl "$root/usr/local/bin/daqctl"

# 2. the system user and group
install -D -m 0644 "$here/daqd.sysusers.conf" "$root/etc/sysusers.d/daqd.conf"
if [ -n "$root" ]; then
    systemd-sysusers --root="$root" "$root/etc/sysusers.d/daqd.conf"
else
    systemd-sysusers /etc/sysusers.d/daqd.conf
fi

# 3. the unit, its documentation, and a configuration if there is none yet
install -D -m 0644 "$here/daqd.service" "$root/etc/systemd/system/daqd.service"
if [ "$serial_only" -eq 1 ]; then
    install -D -m 0644 "$here/serial-only.conf" \
        "$root/etc/systemd/system/daqd.service.d/serial-only.conf"
fi
if [ -f "$source_path/docs/systemd.md" ]; then       # the unit's Documentation=
    install -D -m 0644 "$source_path/docs/systemd.md" "$prefix/share/doc/systemd.md"
fi
if [ ! -e "$root/etc/daqd/daqd.toml" ]; then
    if [ -f "$source_path/examples/daqd.toml" ]; then     # the annotated example (sim driver)
        install -D -m 0644 "$source_path/examples/daqd.toml" "$root/etc/daqd/daqd.toml"
    else
        install -d -m 0755 "$root/etc/daqd"
        printf '# daqd configuration: see examples/daqd.toml in the source\n[driver]\nname = "sim"\n' \
            > "$root/etc/daqd/daqd.toml"
        chmod 0644 "$root/etc/daqd/daqd.toml"
    fi
    echo "install.sh: wrote /etc/daqd/daqd.toml (the sim driver): set [driver] for your board"
fi

# 4. daqctl for a person: membership of the group daqd
if [ -n "$add_user" ]; then
    if [ -n "$root" ]; then
        echo "install.sh: --add-user ignored with DESTDIR" >&2
    else
        usermod -a -G daqd "$add_user"
        echo "install.sh: $add_user is now in the group daqd (takes effect at next login)"
    fi
fi

# 5. enable (and start); staged, only the boot-time link
if [ -n "$root" ]; then
    if command -v systemctl >/dev/null 2>&1; then
        systemctl --root="$root" enable daqd.service
    fi
else
    systemctl daemon-reload
    if [ "$start" -eq 1 ]; then
        systemctl enable --now daqd.service
    else
        systemctl enable daqd.service
    fi
fi
