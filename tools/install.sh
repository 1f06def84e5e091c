#!/usr/bin/env bash
# Install movexd on a Raspberry Pi (or any systemd Linux box).
#
#   sudo tools/install.sh                  # PREFIX=/usr/local, straight onto this system
#   DESTDIR=/tmp/stage tools/install.sh    # staged install (packaging, tests); no users made
#
# What goes where (PREFIX=/usr/local by default):
#   $PREFIX/lib/movexd/venv      the package and its dependencies, in a virtualenv
#                                (Debian's python is "externally managed": no system pip)
#   $PREFIX/bin/movexd, movexctl, movex-log, movex-sim   symlinks into the venv
#   /etc/systemd/system/movexd.service      the unit, ExecStart pointing at $PREFIX/bin
#   /etc/sysusers.d/movexd.conf             the movex user and group (systemd-sysusers)
#   /etc/udev/rules.d/99-movex-imu.rules    /dev/movex-imu
#   /etc/systemd/network/80-can0.network    can0 at 1 Mbit/s
#   /etc/movexd/movexd.yaml                 the configuration (never overwritten)
#   $PREFIX/share/doc/movexd/operating.md, bash completion for movexctl
#
# Environment: DESTDIR, PREFIX, PYTHON (default python3), SYSCONFDIR (default /etc),
# MOVEX_VENV_ARGS (extra args to "python -m venv", e.g. --system-site-packages to use apt's
# numpy on a Pi), MOVEX_PIP_ARGS (extra pip args, e.g. --no-deps for a quick staged test),
# MOVEX_SKIP_VENV=1 (files only).
set -euo pipefail

SRC="$(cd "$(dirname "$0")/.." && pwd)"
DESTDIR="${DESTDIR:-}"
PREFIX="${PREFIX:-/usr/local}"
SYSCONFDIR="${SYSCONFDIR:-/etc}"
PYTHON="${PYTHON:-python3}"
VENV="$PREFIX/lib/movexd/venv"
UNITDIR="$SYSCONFDIR/systemd/system"
D="$DESTDIR"

say() { printf 'install: %s\n' "$*"; }

install -d -m 0755 "$D$PREFIX/bin" "$D$PREFIX/lib/movexd" "$D$SYSCONFDIR/movexd" \
    "$D$UNITDIR" "$D$SYSCONFDIR/sysusers.d" "$D$SYSCONFDIR/udev/rules.d" \
    "$D$SYSCONFDIR/systemd/network" "$D$PREFIX/share/doc/movexd" \
    "$D$PREFIX/share/bash-completion/completions"

# -- the package, in a venv ----------------------------------------------------------------
if [ "${MOVEX_SKIP_VENV:-0}" != 1 ]; then
    say "creating the venv $VENV"
    # shellcheck disable=SC2086
    "$PYTHON" -m venv ${MOVEX_VENV_ARGS:-} "$D$VENV"
    # shellcheck disable=SC2086
    "$D$VENV/bin/python" -m pip install --quiet --disable-pip-version-check \
        ${MOVEX_PIP_ARGS:-} "$SRC"
    if [ -n "$D" ]; then
        # A venv records its own path; staged under DESTDIR, strip DESTDIR so it works once
        # the tree is copied to /.
        grep -rlF -- "$D$VENV" "$D$VENV/bin" | while read -r f; do
            sed -i "s|$D$VENV|$VENV|g" "$f"
        done
    fi
    for cmd in movexd movexctl movex-log movex-sim movex-mip movex-fit; do
        # Relative links, so they resolve inside DESTDIR as well as on the target.
        ln -sfn "../lib/movexd/venv/bin/$cmd" "$D$PREFIX/bin/$cmd"
    done
else
    say "MOVEX_SKIP_VENV=1: not installing the Python package"
fi
COMP="$D$PREFIX/share/bash-completion/completions/movexctl"
for py in "$D$VENV/bin/python" "$PYTHON"; do
    if PYTHONPATH="$SRC" "$py" -m movexd.ctl completion bash > "$COMP" 2>/dev/null; then
        chmod 0644 "$COMP"
        break
    fi
    rm -f "$COMP"
done
[ -f "$COMP" ] || say "note: no Python could run movexctl; bash completion not installed"

# -- system files -------------------------------------------------------------------------
sed -e "s|^ExecStart=/usr/local/bin/movexd|ExecStart=$PREFIX/bin/movexd|" \
    -e "s|^ExecStart=\(.*\) --config /etc/movexd/|ExecStart=\1 --config $SYSCONFDIR/movexd/|" \
    -e "s|file:///usr/local/share/doc|file://$PREFIX/share/doc|" \
    "$SRC/systemd/movexd.service" > "$D$UNITDIR/movexd.service"
chmod 0644 "$D$UNITDIR/movexd.service"
install -m 0644 "$SRC/systemd/movexd-sysusers.conf" "$D$SYSCONFDIR/sysusers.d/movexd.conf"
install -m 0644 "$SRC/systemd/99-movex-imu.rules" "$D$SYSCONFDIR/udev/rules.d/99-movex-imu.rules"
install -m 0644 "$SRC/systemd/80-can0.network" "$D$SYSCONFDIR/systemd/network/80-can0.network"
[ -f "$SRC/docs/operating.md" ] && install -m 0644 "$SRC/docs/operating.md" \
    "$D$PREFIX/share/doc/movexd/operating.md"

CONF="$D$SYSCONFDIR/movexd/movexd.yaml"
if [ -f "$SRC/config/movexd.yaml" ]; then
    if [ -e "$CONF" ]; then
        install -m 0644 "$SRC/config/movexd.yaml" "$CONF.new"
        say "kept your $SYSCONFDIR/movexd/movexd.yaml; the shipped one is movexd.yaml.new"
    else
        install -m 0644 "$SRC/config/movexd.yaml" "$CONF"
    fi
else
    say "note: no config/movexd.yaml in the source tree; write $SYSCONFDIR/movexd/movexd.yaml yourself"
fi
if [ -d "$SRC/config" ]; then  # controller files and other shipped data
    find "$SRC/config" -maxdepth 1 -type f ! -name 'movexd.yaml' ! -name '.*' -print0 |
        while IFS= read -r -d '' f; do
            install -m 0644 "$f" "$D$SYSCONFDIR/movexd/$(basename "$f").dist"
        done
fi

# -- users and reloads: only on the live system --------------------------------------------
if [ -n "$D" ]; then
    say "DESTDIR set: not creating the movex user/group (systemd-sysusers does it on the target"
    say "  from $SYSCONFDIR/sysusers.d/movexd.conf) and not reloading systemd/udev"
elif [ "$(id -u)" != 0 ]; then
    say "not root: skipped creating the movex user/group and reloading systemd/udev"
else
    if command -v systemd-sysusers >/dev/null; then
        systemd-sysusers "$SYSCONFDIR/sysusers.d/movexd.conf"
    else
        getent group movex >/dev/null || groupadd --system movex
        getent passwd movex >/dev/null || useradd --system --gid movex --groups dialout \
            --home-dir /var/lib/movexd --no-create-home --shell /usr/sbin/nologin movex
    fi
    if command -v udevadm >/dev/null; then
        udevadm control --reload-rules 2>/dev/null && udevadm trigger --subsystem-match=tty 2>/dev/null || true
    fi
    if [ -d /run/systemd/system ]; then
        systemctl daemon-reload
        systemctl try-reload-or-restart systemd-networkd 2>/dev/null || true
    fi
    say "done. Next: edit $SYSCONFDIR/movexd/movexd.yaml, then: systemctl enable --now movexd"
    say "operators: usermod -aG movex <user> to use movexctl without sudo"
fi
