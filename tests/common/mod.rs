//! Helpers shared by the integration tests.

use std::process::Command;

/// A command that runs the `istnet` binary of this build. For a cross
/// build, `ISTNET_CLI_RUNNER` (set by cross/build.sh) holds the qemu
/// command line that runs the foreign binary.
pub fn istnet() -> Command {
    let bin = env!("CARGO_BIN_EXE_istnet");
    let runner = std::env::var("ISTNET_CLI_RUNNER").unwrap_or_default();
    let mut words = runner.split_whitespace();
    match words.next() {
        Some(program) => {
            let mut c = Command::new(program);
            c.args(words).arg(bin);
            c
        }
        None => Command::new(bin),
    }
}

/// Runs `istnet ARGS` to completion: (success, stdout, stderr).
// Not every test binary that includes this module runs commands this way.
#[allow(dead_code)]
pub fn run(args: &[&str]) -> (bool, String, String) {
    let out = istnet().args(args).output().expect("run istnet");
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}
