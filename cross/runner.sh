#!/usr/bin/env bash
# Prints cross/config.toml's qemu runner for a target (the one source of
# the emulator's command line), with another emulated core where one is
# given.
#
#   cross/runner.sh TARGET [CPU]
set -euo pipefail
cd "$(dirname "$0")/.."
t=${1:?usage: cross/runner.sh TARGET [CPU]}
line=$(sed -n "/^\[target.$t\]/,/^\[/s/^runner = \"\(.*\)\"/\1/p" cross/config.toml)
[ -n "$line" ] || { echo "cross/runner.sh: no runner for $t in cross/config.toml" >&2; exit 2; }
[ -z "${2:-}" ] || line=$(echo "$line" | sed "s/-cpu [^ ]*/-cpu $2/")
echo "$line"
