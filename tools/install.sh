#!/usr/bin/env bash
# Install movexd on a Raspberry Pi (or any systemd Linux box).
#
#   sudo tools/install.sh                  # PREFIX=/usr/local, straight onto this system
#   DESTDIR=/tmp/stage tools/install.sh    # staged install (packaging, tests); no users made
#
# What goes where (PREFIX=/usr/local by default):
#   $PREFIX/lib/movexd/venv      the package and its dependencies, in a virtualenv
#                                (Debian's python is "externally managed": no system pip)
#   $PREFIX/bin/movexd, movexctl, movex-log, movex-sim, movex-mip, movex-fit   links into the venv
#   /etc/systemd/system/movexd.service      the unit, ExecStart pointing at $PREFIX/bin
#   /etc/sysusers.d/movexd.conf             the movex user and group (systemd-sysusers)
#   /etc/udev/rules.d/99-movex-imu.rules    /dev/movex-imu
#   /etc/systemd/network/80-can0.network    can0 at 1 Mbit/s
#   /etc/movexd/movexd.yaml                 the configuration
#   /etc/movexd/controllers/*.yaml          the shipped WOP and PHI controllers
#   /etc/movexd/sim.yaml                    the simulator configuration (movexd --sim)
#   $PREFIX/share/doc/movexd/*.md           the documentation
#   $PREFIX/share/bash-completion/completions/<command>, $PREFIX/share/zsh/site-functions/_movex
# Files under /etc/movexd are never overwritten: a newer shipped one is saved beside as NAME.new.
# Check the result: movexd check-config [--root DESTDIR] DESTDIR/etc/movexd/movexd.yaml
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
    "$D$PREFIX/share/bash-completion/completions" "$D$PREFIX/share/zsh/site-functions"
# The command names: one list, movexd/programs.py (stdlib only, so any python3 reads it).
COMMANDS="$(PYTHONPATH="$SRC" "$PYTHON" -m movexd.completion commands)"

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
    for cmd in $COMMANDS; do
        # Relative links, so they resolve inside DESTDIR as well as on the target.
        ln -sfn "../lib/movexd/venv/bin/$cmd" "$D$PREFIX/bin/$cmd"
    done
else
    say "MOVEX_SKIP_VENV=1: not installing the Python package"
fi
# Completions, generated from the commands' own parsers (movexd/completion.py).
BASHCOMP="$D$PREFIX/share/bash-completion/completions"
ZSHCOMP="$D$PREFIX/share/zsh/site-functions/_movex"
comp_ok=0
for py in "$D$VENV/bin/python" "$PYTHON"; do
    [ -x "$py" ] || command -v "$py" >/dev/null || continue
    if PYTHONPATH="$SRC" "$py" -m movexd.completion bash > "$BASHCOMP/movexctl" 2>/dev/null &&
       PYTHONPATH="$SRC" "$py" -m movexd.completion zsh > "$ZSHCOMP" 2>/dev/null; then
        comp_ok=1
        break
    fi
done
if [ "$comp_ok" = 1 ]; then
    chmod 0644 "$BASHCOMP/movexctl" "$ZSHCOMP"
    # bash-completion loads a command's completion from the file of its name: one script, a
    # link per command.
    for cmd in $COMMANDS; do
        [ "$cmd" = movexctl ] || ln -sfn movexctl "$BASHCOMP/$cmd"
    done
else
    rm -f "$BASHCOMP/movexctl" "$ZSHCOMP"
    say "note: no Python could run movexd.completion; shell completions not installed"
fi

# -- system files -------------------------------------------------------------------------
sed -e "s|^ExecStart=/usr/local/bin/movexd|ExecStart=$PREFIX/bin/movexd|" \
    -e "s|^ExecStart=\(.*\) --config /etc/movexd/|ExecStart=\1 --config $SYSCONFDIR/movexd/|" \
    -e "s|file:///usr/local/share/doc|file://$PREFIX/share/doc|" \
    "$SRC/systemd/movexd.service" > "$D$UNITDIR/movexd.service"
chmod 0644 "$D$UNITDIR/movexd.service"
install -m 0644 "$SRC/systemd/movexd-sysusers.conf" "$D$SYSCONFDIR/sysusers.d/movexd.conf"
install -m 0644 "$SRC/systemd/99-movex-imu.rules" "$D$SYSCONFDIR/udev/rules.d/99-movex-imu.rules"
install -m 0644 "$SRC/systemd/80-can0.network" "$D$SYSCONFDIR/systemd/network/80-can0.network"
for f in "$SRC"/docs/*.md; do
    [ -f "$f" ] && install -m 0644 "$f" "$D$PREFIX/share/doc/movexd/$(basename "$f")"
done

# Configuration: everything under config/ (movexd.yaml, sim.yaml, controllers/), never
# overwriting a file an operator may have changed.
install_conf() {  # SOURCE TARGET: install, or save as TARGET.new beside a different TARGET
    local src="$1" dst="$2"
    install -d -m 0755 "$(dirname "$dst")"
    if [ ! -e "$dst" ]; then
        install -m 0644 "$src" "$dst"
    elif ! cmp -s "$src" "$dst"; then
        install -m 0644 "$src" "$dst.new"
        say "kept your ${dst#"$D"}; the shipped one is ${dst#"$D"}.new"
    fi
}
CONFDIR="$D$SYSCONFDIR/movexd"
if [ -d "$SRC/config" ]; then
    TMP="$(mktemp -d)"
    trap 'rm -rf "$TMP"' EXIT
    (cd "$SRC/config" && find . -type f ! -name '.*' ! -name '*.new' -print0) |
        while IFS= read -r -d '' rel; do
            rel="${rel#./}"
            src="$SRC/config/$rel"
            if [ "$rel" = sim.yaml ]; then
                # In the checkout the simulator's socket, telemetry and calibration live in
                # ../.run beside config/; installed, in the user's home (the path is expanded).
                sed -e 's|\.\./\.run/|~/.movexd-sim/|' -e '1i\
# Installed by make install: what the checkout keeps in ../.run/ is in ~/.movexd-sim/ here.' \
                    "$src" > "$TMP/sim.yaml"
                src="$TMP/sim.yaml"
            fi
            install_conf "$src" "$CONFDIR/$rel"
        done
fi
[ -f "$SRC/config/movexd.yaml" ] ||
    say "note: no config/movexd.yaml in the source tree; write $SYSCONFDIR/movexd/movexd.yaml yourself"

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
