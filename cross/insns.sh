#!/usr/bin/env bash
# aarch64 instructions per inference of exported IST-Net graphs, counted by
# qemu's instruction-count plugin (docs/CROSS.md, "Counting instructions").
#
#   cross/insns.sh MODEL.onnx [MODEL.onnx ...]
#   CPU=cortex-a72 cross/insns.sh ...     another emulated core (default cortex-a76)
#   ARCH=x86_64 cross/insns.sh ...        x86-64 instructions (qemu-x86_64 -cpu max:
#                                         AVX2, no AVX-512; the host's build)
#   FRAMES=1 cross/insns.sh MODEL.onnx    instructions per frame of `istnet run`
#                                         (one thread) on frames of five objects
#   FRAMES=1 BINARY=PATH cross/insns.sh ...
#                                         of that istnet binary (a bundle's) instead
#   TRACT_ALONE=1 cross/insns.sh ...      tract's plan without the crate's kernels
#   PROFILE=1 cross/insns.sh ...          also the instructions by function
#                                         (cross/tbprof.c, cross/profile.py)
#
# Builds the tract_check example (FRAMES: the istnet binary) for aarch64
# and the plugin (once, into target/qemu-plugin), runs each model with 1
# and 1 + EXTRA (default 2) timed runs of one object (FRAMES: frames), and
# prints the difference divided by EXTRA: instructions per inference (per
# frame), without loading and optimisation. ISTNET_ISA, where set, goes
# to the guest.
set -euo pipefail
cd "$(dirname "$0")/.."
[ $# -gt 0 ] || { echo "usage: cross/insns.sh MODEL.onnx [MODEL.onnx ...]" >&2; exit 2; }
extra=${EXTRA:-2}
arch=${ARCH:-aarch64}
case "$arch" in
    aarch64) cpu=${CPU:-cortex-a76} ;;
    x86_64) cpu=${CPU:-max} ;;
    *) echo "cross/insns.sh: ARCH=$arch: aarch64 or x86_64" >&2; exit 2 ;;
esac
alone=()
[ -n "${TRACT_ALONE:-}" ] && alone=(--tract-alone)
t=aarch64-unknown-linux-gnu

bash cross/install.sh
plugin=target/qemu-plugin/libinsn.so
if [ ! -f "$plugin" ]; then
    # qemu-user ships no plugins; the source package of the same qemu has
    # the instruction-count example (tests/plugin/insn.c).
    SUDO=""
    [ "$(id -u)" -eq 0 ] || SUDO="sudo"
    if ! apt-get source --print-uris qemu >/dev/null 2>&1 || ! pkg-config --exists glib-2.0; then
        printf 'Types: deb-src\nURIs: http://deb.debian.org/debian\nSuites: bookworm\nComponents: main\nSigned-By: /usr/share/keyrings/debian-archive-keyring.gpg\n' \
            | $SUDO tee /etc/apt/sources.list.d/deb-src.sources >/dev/null
        $SUDO apt-get update -qq
        DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq libglib2.0-dev
    fi
    src=target/qemu-plugin/src
    mkdir -p "$src"
    (cd "$src" && apt-get source --download-only qemu >/dev/null 2>&1)
    tar xJf "$src"/qemu_*.orig.tar.xz -C "$src" --wildcards \
        '*/include/qemu/qemu-plugin.h' '*/tests/plugin/insn.c'
    top=$(echo "$src"/qemu-*/)
    gcc -shared -fPIC -O2 -o "$plugin" "$top/tests/plugin/insn.c" \
        -I"$top/include/qemu" $(pkg-config --cflags --libs glib-2.0)
fi

if [ -n "${PROFILE:-}" ] && [ ! -f target/qemu-plugin/libtbprof.so ]; then
    top=$(echo target/qemu-plugin/src/qemu-*/)
    gcc -shared -fPIC -O2 -o target/qemu-plugin/libtbprof.so cross/tbprof.c \
        -I"$top/include/qemu" $(pkg-config --cflags --libs glib-2.0)
fi

rec=target/five-objects
[ -z "${FRAMES:-}" ] || bash cross/five_objects.sh "$rec"

if [ "$arch" = x86_64 ]; then
    emulator=(qemu-x86_64 -cpu "$cpu")
else
    read -r -a emulator <<< "$(bash cross/runner.sh "$t" "$cpu")"
fi
if [ -n "${FRAMES:-}" ] && [ -n "${BINARY:-}" ]; then
    bin=$BINARY
elif [ "$arch" = x86_64 ]; then
    # The host's own build (the README's), run on qemu's x86-64 model.
    if [ -n "${FRAMES:-}" ]; then
        cargo build --release --locked
        bin=target/release/istnet
    else
        cargo build --release --locked --example tract_check
        bin=target/release/examples/tract_check
    fi
else
    if [ -n "${FRAMES:-}" ]; then
        RUSTC=/usr/bin/rustc RUSTDOC=/usr/bin/rustdoc /usr/bin/cargo build --release --locked \
            --config cross/config.toml --target-dir target/cross --target "$t" -p istnet-edge --bin istnet
        bin=target/cross/$t/release/istnet
    else
        RUSTC=/usr/bin/rustc RUSTDOC=/usr/bin/rustdoc /usr/bin/cargo build --release --locked \
            --config cross/config.toml --target-dir target/cross --target "$t" -p istnet-kernels --example tract_check
        bin=target/cross/$t/release/examples/tract_check
    fi
fi
[ -n "${ISTNET_ISA:-}" ] && emulator+=(-E "ISTNET_ISA=$ISTNET_ISA")

guest() {  # plugin, model, runs -> the plugin's output
    if [ -n "${FRAMES:-}" ]; then
        "${emulator[@]}" -plugin "$1" -d plugin "$bin" run --model "$2" --source "replay:$rec" \
            --max-frames "$3" --output file:/dev/null 2>&1 >/dev/null
    else
        "${emulator[@]}" -plugin "$1" -d plugin "$bin" "$2" --runs "$3" "${alone[@]}" 2>&1 >/dev/null
    fi
}

count() {  # model, runs -> total guest instructions
    guest "$plugin" "$1" "$2" | sed -n 's/^total insns: \([0-9]*\)$/\1/p'
}

for model in "$@"; do
    a=$(count "$model" 1)
    b=$(count "$model" $((1 + extra)))
    [ -n "$a" ] && [ -n "$b" ] || { echo "$model: no instruction count (did tract_check fail?)" >&2; exit 1; }
    if [ -n "${FRAMES:-}" ]; then
        echo "$model: $(( (b - a) / extra )) $arch instructions per frame of istnet run (five objects, one thread, $cpu${ISTNET_ISA:+, ISTNET_ISA=$ISTNET_ISA})"
    else
        echo "$model: $(( (b - a) / extra )) $arch instructions per inference (one object, $cpu${ISTNET_ISA:+, ISTNET_ISA=$ISTNET_ISA})"
    fi
    if [ -n "${PROFILE:-}" ]; then
        blocks=$(mktemp -d)
        guest target/qemu-plugin/libtbprof.so "$model" 1 | grep '^TB ' > "$blocks/few"
        guest target/qemu-plugin/libtbprof.so "$model" $((1 + extra)) | grep '^TB ' > "$blocks/more"
        python3 cross/profile.py "$bin" "$blocks/few" "$blocks/more" "$extra" "${TOP:-15}"
        rm -r "$blocks"
    fi
done
