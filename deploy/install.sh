#!/bin/sh
# Install edge-agent as a service on a clinic box (Debian/Ubuntu, systemd).
#
#   sudo deploy/install.sh            # from a checkout of the repository
#   sudo deploy/install.sh --no-start # install and enable, but do not start now
#
# What it does, each step idempotent:
#   1. a system user `edge-agent` in groups video (webcams), dialout (serial), plugdev (OAK);
#   2. a virtualenv in /opt/edge-agent with edge-agent[all], linked as /usr/local/bin/edge-agent;
#   3. the udev rules (stable serial names, FTDI latency 1 ms, OAK USB access), reloaded;
#   4. /etc/edge-agent/config.toml from deploy/config.example.toml, only if there is none;
#   5. /var/lib/edge-agent for the database and videos;
#   6. the systemd unit, enabled (and started unless --no-start).
set -eu

START=1
for arg in "$@"; do
  case "$arg" in
    --no-start) START=0 ;;
    -h|--help) sed -n '2,14p' "$0"; exit 0 ;;
    *) echo "install.sh: unknown option $arg" >&2; exit 2 ;;
  esac
done

if [ "$(id -u)" -ne 0 ]; then
  echo "install.sh: run as root (sudo $0)" >&2
  exit 2
fi

SRC=$(cd "$(dirname "$0")/.." && pwd)
PREFIX=/opt/edge-agent
PYTHON=${PYTHON:-python3}

if ! "$PYTHON" -c 'import sys; sys.exit(sys.version_info < (3, 11))'; then
  echo "install.sh: edge-agent needs Python 3.11 or newer ($PYTHON is older)" >&2
  exit 1
fi

echo "== user and groups"
getent group plugdev >/dev/null || groupadd --system plugdev
getent group edge-agent >/dev/null || groupadd --system edge-agent
if ! id edge-agent >/dev/null 2>&1; then
  useradd --system --gid edge-agent --home-dir /var/lib/edge-agent --shell /usr/sbin/nologin \
    edge-agent
fi
usermod -a -G video,dialout,plugdev edge-agent

echo "== virtualenv in $PREFIX"
[ -x "$PREFIX/bin/python" ] || "$PYTHON" -m venv "$PREFIX"
"$PREFIX/bin/pip" install --quiet --upgrade pip
"$PREFIX/bin/pip" install --quiet "$SRC[all]"
ln -sf "$PREFIX/bin/edge-agent" /usr/local/bin/edge-agent
mkdir -p "$PREFIX/docs"
cp "$SRC/docs/hil-cameras.md" "$PREFIX/docs/"

echo "== udev rules"
install -m 0644 "$SRC/deploy/udev/99-edge-agent.rules" /etc/udev/rules.d/99-edge-agent.rules
udevadm control --reload-rules
udevadm trigger --subsystem-match=tty --subsystem-match=usb --subsystem-match=usb-serial \
  --subsystem-match=video4linux

echo "== config and data"
install -d -m 0755 /etc/edge-agent
if [ ! -e /etc/edge-agent/config.toml ]; then
  install -m 0644 "$SRC/deploy/config.example.toml" /etc/edge-agent/config.toml
  echo "   wrote /etc/edge-agent/config.toml: edit the devices, then check it with"
  echo "   edge-agent doctor --config /etc/edge-agent/config.toml"
else
  echo "   keeping the existing /etc/edge-agent/config.toml"
fi
install -d -m 0750 -o edge-agent -g edge-agent /var/lib/edge-agent

echo "== systemd unit"
install -m 0644 "$SRC/deploy/edge-agent.service" /etc/systemd/system/edge-agent.service
systemctl daemon-reload
systemctl enable edge-agent.service
if [ "$START" -eq 1 ]; then
  systemctl restart edge-agent.service
  systemctl --no-pager status edge-agent.service || true
fi
echo "done. Check the hardware with: edge-agent doctor"
