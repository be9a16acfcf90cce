#!/bin/sh
# Installs this bundle on the board (docs/BOARDS.md): the binary, models
# and board profile in /opt/istnet, the udev rules, and the systemd unit,
# enabled and started. Run as root from anywhere:
#
#   sudo ./install.sh              install, enable and start the service
#   sudo ./install.sh --no-start   install and enable; start it yourself
#   DESTDIR=/tmp/root ./install.sh --files-only
#                                  the files alone, under DESTDIR (no user,
#                                  no udev or systemd calls)
set -eu
here=$(cd "$(dirname "$0")" && pwd)
start=1
files_only=0
for arg in "$@"; do
    case "$arg" in
        --no-start) start=0 ;;
        --files-only) files_only=1 ;;
        *) echo "install.sh: unknown argument '$arg' (--no-start, --files-only)" >&2; exit 2 ;;
    esac
done
root=${DESTDIR:-}
prefix=/opt/istnet
for f in bin/istnet board.toml BOARDS.md istnet.service 99-istnet.rules; do
    [ -f "$here/$f" ] || { echo "install.sh: $here/$f is missing: not a whole bundle" >&2; exit 1; }
done
if [ "$files_only" -eq 0 ] && [ "$(id -u)" -ne 0 ]; then
    echo "install.sh: run as root (sudo ./install.sh), or --files-only with DESTDIR" >&2
    exit 1
fi

install -d "$root$prefix/bin" "$root$prefix/models"
install -m 0755 "$here/bin/istnet" "$root$prefix/bin/istnet"
install -m 0644 "$here"/models/*.onnx "$root$prefix/models/"
install -m 0644 "$here/board.toml" "$here/BOARDS.md" "$root$prefix/"
install -D -m 0644 "$here/99-istnet.rules" "$root/etc/udev/rules.d/99-istnet.rules"
install -D -m 0644 "$here/istnet.service" "$root/etc/systemd/system/istnet.service"
echo "installed into $root$prefix, $root/etc/udev/rules.d, $root/etc/systemd/system"
[ "$files_only" -eq 1 ] && exit 0

for group in dialout plugdev video; do
    getent group "$group" >/dev/null || groupadd --system "$group"
done
if ! id istnet >/dev/null 2>&1; then
    useradd --system --home-dir "$prefix" --no-create-home --shell /usr/sbin/nologin \
        --user-group istnet
fi
usermod -a -G dialout,plugdev,video istnet
udevadm control --reload-rules
udevadm trigger
systemctl daemon-reload
systemctl enable istnet.service
if [ "$start" -eq 1 ]; then
    systemctl restart istnet.service
    echo "istnet.service started: journalctl -u istnet -f shows it"
fi
echo "check: $prefix/bin/istnet devices; $prefix/bin/istnet run --board $prefix/board.toml --max-frames 30 --output jsonl"
