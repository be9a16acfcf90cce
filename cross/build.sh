#!/usr/bin/env bash
# Cross-builds istnet for ARM boards with Debian's Rust toolchain, and
# optionally runs the test suite under qemu-user. See docs/CROSS.md.
#
#   cross/build.sh                    release build for aarch64 and armv7
#   cross/build.sh aarch64            one target
#   cross/build.sh --test aarch64     also run the workspace's tests under qemu
#   cross/build.sh armv7 --run -- ARGS  also run `istnet ARGS` under qemu
#
#   FEATURES=std cross/build.sh armv7  only these features (default: the crate's defaults)
#
# Binaries land in target/cross/<triple>/release/istnet.
set -euo pipefail
cd "$(dirname "$0")/.."

run_tests=0
run_args=()
targets=()
while [ $# -gt 0 ]; do
    case "$1" in
        --test) run_tests=1 ;;
        --run) ;;
        --) shift; run_args=("$@"); break ;;
        aarch64) targets+=(aarch64-unknown-linux-gnu) ;;
        armv7) targets+=(armv7-unknown-linux-gnueabihf) ;;
        *) echo "cross/build.sh: unknown argument '$1' (aarch64, armv7, --test, --run -- ARGS)" >&2; exit 2 ;;
    esac
    shift
done
[ ${#targets[@]} -gt 0 ] || targets=(aarch64-unknown-linux-gnu armv7-unknown-linux-gnueabihf)

bash cross/install.sh

# Debian's cargo and rustc, by full path: rustup's come first on PATH.
cargo_cross() {
    # The subcommand first, our options next, the caller's (which may end
    # with `-- test-binary args`) last.
    local sub="$1"
    shift
    RUSTC=/usr/bin/rustc RUSTDOC=/usr/bin/rustdoc /usr/bin/cargo "$sub" \
        --config cross/config.toml --target-dir target/cross "$@"
}

features=()
[ -n "${FEATURES:-}" ] && features=(--no-default-features --features "$FEATURES")

for t in "${targets[@]}"; do
    if [ "$run_tests" -eq 1 ]; then
        # (cargo test builds the binary for the integration tests; a
        # separate build would compile part of tract twice, the tests'
        # dependencies unifying other features.)
        echo "== test $t (under qemu)"
        start=$(date +%s)
        # tests/common runs the foreign istnet binary through the same
        # qemu runner cargo uses (cross/config.toml is its one source).
        runner=$(sed -n "/^\[target.$t\]/,/^\[/s/^runner = \"\(.*\)\"/\1/p" cross/config.toml)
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
    if [ ${#run_args[@]} -gt 0 ]; then
        cargo_cross run -p istnet-edge --release --locked --quiet --target "$t" "${features[@]}" -- "${run_args[@]}"
    fi
done
