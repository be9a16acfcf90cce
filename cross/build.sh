#!/usr/bin/env bash
# Cross-builds istnet for ARM boards with Debian's Rust toolchain, and
# optionally runs the test suite under qemu-user. See docs/CROSS.md.
#
#   cross/build.sh                    release build for aarch64 and armv7
#   cross/build.sh aarch64            one target
#   cross/build.sh --test aarch64     also run the workspace's tests under qemu
#   cross/build.sh armv7 --run -- ARGS  also run `istnet ARGS` under qemu
#   cross/build.sh armv7 --check MODEL.onnx
#                                     the tract check (the tract_check example:
#                                     the model against its vectors) under qemu
#
#   FEATURES=std cross/build.sh armv7  only these features (default: the crate's defaults)
#   CROSS_CARGO_CONFIG=KEY=VALUE cross/build.sh ...
#                                     one more cargo --config setting (.ci/run:
#                                     tract-core's opt-level for the aarch64 suite)
#
#   cross/build.sh --board NAME       the bundle for boards/NAME.toml in dist/NAME/
#                                     (docs/BOARDS.md): its target, target-cpu and
#                                     features, the size-tuned `dist` profile
#   cross/build.sh --board NAME --binary PATH
#                                     the bundle around a binary built elsewhere
#                                     (on the board, with a camera's SDK)
#
# Binaries land in target/cross/<triple>/release/istnet.
set -euo pipefail
cd "$(dirname "$0")/.."

run_tests=0
run_args=()
targets=()
board=""
binary=""
check=()
while [ $# -gt 0 ]; do
    case "$1" in
        --board) board="${2:?--board NAME}"; shift ;;
        --binary) binary="${2:?--binary PATH}"; shift ;;
        --check) check+=("${2:?--check MODEL.onnx}"); shift ;;
        --test) run_tests=1 ;;
        --run) ;;
        --) shift; run_args=("$@"); break ;;
        aarch64) targets+=(aarch64-unknown-linux-gnu) ;;
        armv7) targets+=(armv7-unknown-linux-gnueabihf) ;;
        *) echo "cross/build.sh: unknown argument '$1' (aarch64, armv7, --test, --run -- ARGS, --board NAME [--binary PATH])" >&2; exit 2 ;;
    esac
    shift
done
[ ${#targets[@]} -gt 0 ] || targets=(aarch64-unknown-linux-gnu armv7-unknown-linux-gnueabihf)
[ -z "$binary" ] || [ -n "$board" ] || { echo "cross/build.sh: --binary goes with --board" >&2; exit 2; }

bash cross/install.sh

# Debian's cargo and rustc, by full path: rustup's come first on PATH.
cargo_cross() {
    # The subcommand first, our options next, the caller's (which may end
    # with `-- test-binary args`) last.
    local sub="$1"
    shift
    RUSTC=/usr/bin/rustc RUSTDOC=/usr/bin/rustdoc /usr/bin/cargo "$sub" \
        --config cross/config.toml ${CROSS_CARGO_CONFIG:+--config "$CROSS_CARGO_CONFIG"} \
        --target-dir "${target_dir:-target/cross}" "$@"
}

features=()
[ -n "${FEATURES:-}" ] && features=(--no-default-features --features "$FEATURES")

if [ -n "$board" ]; then
    profile=boards/$board.toml
    [ -f "$profile" ] || { echo "cross/build.sh: no $profile (boards: $(ls boards | sed 's/\.toml$//' | tr '\n' ' '))" >&2; exit 2; }
    # target, target-cpu, features, model file: the profile's, read with
    # Python's TOML parser (istnet checks the whole file when it runs).
    read -r t cpu board_features model < <(python3 - "$profile" <<'PY'
import sys, tomllib
b = tomllib.load(open(sys.argv[1], "rb"))
print(b["build"]["target"], b["build"]["target-cpu"], ",".join(b["build"]["features"]), b["model"]["file"])
PY
)
    # The GNU toolchain's prefix for the target (none for the host).
    case "$t" in
        aarch64-*) gnu=aarch64-linux-gnu- ;;
        armv7-*) gnu=arm-linux-gnueabihf- ;;
        *) gnu= ;;
    esac
    if [ -z "$binary" ]; then
        features=${FEATURES:-$board_features}
        cc=${gnu}gcc
        # The camera drivers link their SDK for the target (docs/CAMERAS.md).
        if [[ ",$features," == *,realsense,* ]] && [ "$($cc -print-file-name=librealsense2.so)" = librealsense2.so ]; then
            echo "cross/build.sh: $board's features name realsense, which links librealsense2 for $t: not found by $cc." >&2
            echo "  Install it for $t (docs/CAMERAS.md), build on the board and package with --binary," >&2
            echo "  or FEATURES=std,model for a bundle without the camera (sim and replay sources only)." >&2
            exit 1
        fi
        if [[ ",$features," == *,oak,* ]] && [ "$t" != "$(rustc -vV | sed -n 's/^host: //p')" ]; then
            echo "cross/build.sh: $board's features name oak, whose bindings build DepthAI-Core for the host only." >&2
            echo "  Build on the board and package with --binary, or FEATURES=std,model for a bundle" >&2
            echo "  without the camera (sim and replay sources only)." >&2
            exit 1
        fi
        echo "== build $board: $t, target-cpu $cpu, features $features, profile dist"
        start=$(date +%s)
        # One target directory per target and CPU: boards that share them
        # share the build; another target-cpu would rebuild everything.
        target_dir=target/boards/$t-$cpu
        args=(build -p istnet-edge --bin istnet --profile dist --locked --target "$t"
            --no-default-features --features "$features")
        # The board's CPU; a position-dependent executable (no dynamic
        # relocations of its own) without unwind tables (the dist profile
        # aborts on panic): docs/BOARDS.md, "The binary".
        flags="-C target-cpu=$cpu -C relocation-model=static -C force-unwind-tables=no"
        if [ "$t" = x86_64-unknown-linux-gnu ]; then
            # The host's own toolchain (the README's), as the release
            # build it is measured against.
            RUSTFLAGS="$flags" cargo "${args[@]}" --target-dir "$target_dir"
        else
            RUSTFLAGS="$flags" cargo_cross "${args[@]}"
        fi
        echo "== $board built in $(( $(date +%s) - start )) s"
        binary=$target_dir/$t/dist/istnet
    fi
    out=dist/$board
    rm -rf "$out"
    mkdir -p "$out/bin" "$out/models"
    cp "$binary" "$out/bin/istnet"
    # The dist profile strips; a binary from elsewhere may not be.
    "${gnu}strip" "$out/bin/istnet"
    # The board's model and the tabletop segmenter's classifier (cameras
    # carry no masks).
    cp "models/$model" models/istnet-classifier.onnx "$out/models/"
    cp "$profile" "$out/board.toml"
    cp docs/BOARDS.md cross/bundle/istnet.service cross/bundle/99-istnet.rules cross/bundle/install.sh "$out/"
    echo "== $out: bin/istnet $(stat -c %s "$out/bin/istnet") bytes, stripped"
    ls -l "$out" "$out/bin" "$out/models"
    exit 0
fi

for t in "${targets[@]}"; do
    if [ "$run_tests" -eq 1 ]; then
        # (cargo test builds the binary for the integration tests; a
        # separate build would compile part of tract twice, the tests'
        # dependencies unifying other features.)
        echo "== test $t (under qemu)"
        start=$(date +%s)
        # tests/common runs the foreign istnet binary through the same
        # qemu runner cargo uses (cross/config.toml is its one source).
        runner=$(bash cross/runner.sh "$t")
        # pty_* tests open pseudo-terminals through serialport, whose
        # TCSETS2 ioctl qemu-user does not emulate (ENOSYS): native only.
        # pipeline_* tests run the whole pipeline on many frames (minutes
        # under emulation); the tract checks cover the model on aarch64.
        # With ISTNET_MODELS (exported by training/), the tract check on
        # those models runs too (ignored otherwise).
        models=()
        [ -n "${ISTNET_MODELS:-}" ] && models=(--include-ignored)
        # --lib --tests: the workspace's library and integration tests,
        # not the examples (tract_check alone is a large link for nothing
        # tested).
        ISTNET_CLI_RUNNER="$runner" cargo_cross test --release --locked --target "$t" "${features[@]}" \
            --lib --tests -- --skip pty_ --skip pipeline_ "${models[@]}"
        echo "== $t test suite under qemu, with its build: $(( $(date +%s) - start )) s"
    else
        echo "== build $t"
        cargo_cross build -p istnet-edge --release --locked --target "$t" "${features[@]}"
    fi
    file "target/cross/$t/release/istnet" 2>/dev/null || ls -l "target/cross/$t/release/istnet"
    for model in "${check[@]}"; do
        # The kernels crate alone (-p): its example needs no more.
        cargo_cross build -p istnet-kernels --release --locked --target "$t" --example tract_check
        runner=$(bash cross/runner.sh "$t")
        echo "== tract check of $model on $t (under $runner)"
        # The runner's words, split as the shell splits them.
        # shellcheck disable=SC2086
        $runner "target/cross/$t/release/examples/tract_check" "$model"
    done
    if [ ${#run_args[@]} -gt 0 ]; then
        cargo_cross run -p istnet-edge --release --locked --quiet --target "$t" "${features[@]}" -- "${run_args[@]}"
    fi
done
