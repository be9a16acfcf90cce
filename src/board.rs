//! Board profiles: what one robot board builds, runs and should expect,
//! read from `boards/NAME.toml` (docs/BOARDS.md).
//!
//! A profile names the Rust target and `target-cpu` of the bundle
//! `cross/build.sh --board` makes, the cores and threads to use, the model
//! it runs, the camera and its mode, the serial port, and the figures
//! measured for it with how they were obtained. `istnet run --board FILE`
//! takes its settings ([`Board::run_settings`]), each overridable by its
//! flag.
//!
//! Parsing is strict: a key no profile has, a value of the wrong type or
//! out of range is a [`BoardError`] naming the file, the key and what was
//! expected.

use std::fmt;
use std::path::{Path, PathBuf};

use serde::Deserialize;

use crate::camera::CameraMode;
use crate::spec::SourceSpec;

/// A board profile, as `boards/NAME.toml` writes it.
#[derive(Clone, Debug, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, rename_all = "kebab-case")]
pub struct Board {
    /// boards/NAME.toml's NAME: `cross/build.sh --board NAME` and
    /// `dist/NAME/` (a bundle holds its profile as `board.toml`).
    pub name: String,
    /// The board for people: maker, SoC, cores, clock, operating system.
    pub description: String,
    pub build: Build,
    pub cpu: Cpu,
    pub model: BoardModel,
    pub camera: BoardCamera,
    pub serial: BoardSerial,
    pub expected: Expected,
}

/// How the bundle's binary is built.
#[derive(Clone, Debug, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, rename_all = "kebab-case")]
pub struct Build {
    pub target: Target,
    /// rustc's `-C target-cpu` (`cortex-a76`, `x86-64-v3`, ...).
    pub target_cpu: String,
    /// The crate's features the board needs (the bundle leaves out the rest).
    pub features: Vec<Feature>,
}

/// The Rust targets cross/build.sh builds for.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Deserialize)]
pub enum Target {
    #[serde(rename = "aarch64-unknown-linux-gnu")]
    Aarch64,
    #[serde(rename = "armv7-unknown-linux-gnueabihf")]
    Armv7,
    #[serde(rename = "x86_64-unknown-linux-gnu")]
    X86_64,
}

impl Target {
    /// The target triple.
    pub const fn triple(self) -> &'static str {
        match self {
            Target::Aarch64 => "aarch64-unknown-linux-gnu",
            Target::Armv7 => "armv7-unknown-linux-gnueabihf",
            Target::X86_64 => "x86_64-unknown-linux-gnu",
        }
    }
}

/// The crate's features a bundle may be built with.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Feature {
    Std,
    Model,
    Realsense,
    Oak,
}

impl Feature {
    /// The name Cargo.toml gives it.
    pub const fn name(self) -> &'static str {
        match self {
            Feature::Std => "std",
            Feature::Model => "model",
            Feature::Realsense => "realsense",
            Feature::Oak => "oak",
        }
    }
}

/// The board's CPU, as its maker publishes it, and how much of it to use.
#[derive(Clone, Debug, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, rename_all = "kebab-case")]
pub struct Cpu {
    /// The core type: qemu's `-cpu` name for the instruction counts
    /// (`cortex-a76`, `cortex-a72`, `cortex-a55`; `max` for x86-64).
    pub core: String,
    /// Cores of that type.
    pub cores: u32,
    /// Their published top clock.
    pub clock_ghz: f64,
    /// The kernels' instruction-set level this CPU runs at best
    /// (`ISTNET_ISA`'s names: `dotprod`, `neon`, `avx2`, ...).
    pub isa: String,
    /// `istnet run --threads`: 1 or 2.
    pub threads: u8,
}

/// Which shipped model the board runs.
#[derive(Clone, Debug, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, rename_all = "kebab-case")]
pub struct BoardModel {
    /// A file in models/ (found beside the binary as the shipped ones are).
    pub file: String,
    /// `fp32` or `int8`, as the model's metadata says.
    pub precision: Precision,
    /// The int8 recipe (training.quantize), absent for fp32.
    pub recipe: Option<String>,
}

/// A model's arithmetic.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Precision {
    Fp32,
    Int8,
}

impl Precision {
    /// The name the model's metadata gives it.
    pub const fn name(self) -> &'static str {
        match self {
            Precision::Fp32 => "fp32",
            Precision::Int8 => "int8",
        }
    }
}

/// The camera and its mode.
#[derive(Clone, Debug, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, rename_all = "kebab-case")]
pub struct BoardCamera {
    /// `istnet run --source`: `realsense[:SERIAL]`, `oak[:MXID]`, `sim`, ...
    pub source: String,
    pub width: u32,
    pub height: u32,
    pub fps: u32,
}

/// Where the poses go.
#[derive(Clone, Debug, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, rename_all = "kebab-case")]
pub struct BoardSerial {
    /// The serial device (`/dev/istnet-serial`: the bundle's udev rules
    /// name a USB serial adapter so).
    pub port: String,
    pub baud: u32,
}

/// The figures measured for the board, and how.
#[derive(Clone, Debug, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, rename_all = "kebab-case")]
pub struct Expected {
    /// The commands, emulated CPU and date that gave the figures.
    pub how: String,
    /// Instructions per inference of one object, the float edge graph.
    pub insns_per_inference_fp32: u64,
    /// The same for the int8 edge graph, where it was counted (x86
    /// without VNNI runs tract's int8 too slowly for an emulator, and
    /// qemu 7.2 emulates no AVX-VNNI).
    pub insns_per_inference_int8: Option<u64>,
    /// Instructions per frame of the whole pipeline, 5 objects, with the
    /// board's model.
    pub insns_per_frame_5_objects: u64,
    /// The bundle's stripped binary, in bytes, where its build was
    /// measured.
    pub binary_bytes: Option<u64>,
    /// Instructions per cycle assumed for the estimate (not measured).
    pub assumed_ipc: f64,
    /// An estimate, not a measurement: one core at `clock-ghz`,
    /// `clock × assumed-ipc / insns-per-frame-5-objects` frames a second
    /// ([`Board::estimated_fps`]).
    pub estimated_fps_5_objects: f64,
}

/// The kernels' instruction-set levels by `ISTNET_ISA`'s names (the
/// `model` feature's `Level::ALL`; a test keeps the two the same).
pub const ISA_LEVELS: [&str; 7] = [
    "portable",
    "avx2",
    "avxvnni",
    "avx512",
    "avx512vnni",
    "neon",
    "dotprod",
];

/// A profile that cannot be used: the file, the key and what is wrong.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct BoardError {
    pub file: PathBuf,
    /// The dotted key (`cpu.threads`), empty where the file as a whole is
    /// at fault (unreadable, not TOML).
    pub key: String,
    pub why: String,
}

impl fmt::Display for BoardError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        if self.key.is_empty() {
            write!(f, "board profile {}: {}", self.file.display(), self.why)
        } else {
            write!(
                f,
                "board profile {}: {}: {}",
                self.file.display(),
                self.key,
                self.why
            )
        }
    }
}

impl std::error::Error for BoardError {}

/// What `istnet run` takes from a profile.
#[derive(Clone, Debug, PartialEq)]
pub struct RunSettings {
    pub source: String,
    pub mode: CameraMode,
    /// The model's file name in models/ (`estimator::shipped` finds it).
    pub model: String,
    pub precision: Precision,
    pub threads: u8,
    /// `serial:PORT@BAUD`.
    pub output: String,
}

impl Board {
    /// Reads and checks the profile at `path`.
    pub fn load(path: &Path) -> Result<Board, BoardError> {
        let text = std::fs::read_to_string(path).map_err(|e| BoardError {
            file: path.to_path_buf(),
            key: String::new(),
            why: format!("cannot read it: {e}"),
        })?;
        Board::parse(&text, path)
    }

    /// Parses and checks a profile's text; `file` names it in errors.
    pub fn parse(text: &str, file: &Path) -> Result<Board, BoardError> {
        let error = |key: String, why: String| BoardError {
            file: file.to_path_buf(),
            key,
            why,
        };
        let deserializer = toml::Deserializer::parse(text)
            .map_err(|e| error(String::new(), one_line(&e.to_string())))?;
        let board: Board = serde_path_to_error::deserialize(deserializer).map_err(|e| {
            let key = e.path().to_string();
            let key = if key == "." { String::new() } else { key };
            error(key, one_line(&e.into_inner().to_string()))
        })?;
        board.check().map_err(|(key, why)| error(key.into(), why))?;
        Ok(board)
    }

    /// The checks types alone do not make: ranges, names, agreement.
    fn check(&self) -> Result<(), (&'static str, String)> {
        if self.name.is_empty()
            || !self
                .name
                .chars()
                .all(|c| c.is_ascii_lowercase() || c.is_ascii_digit() || c == '-')
        {
            return Err((
                "name",
                format!(
                    "`{}`: expected lowercase letters, digits and dashes",
                    self.name
                ),
            ));
        }
        if self.build.target_cpu.is_empty() {
            return Err((
                "build.target-cpu",
                "expected rustc's name of the CPU".into(),
            ));
        }
        for needed in [Feature::Std, Feature::Model] {
            if !self.build.features.contains(&needed) {
                return Err((
                    "build.features",
                    format!(
                        "expected `{}` among them: istnet run needs it",
                        needed.name()
                    ),
                ));
            }
        }
        let cpu = &self.cpu;
        if cpu.cores == 0 {
            return Err(("cpu.cores", "expected at least 1".into()));
        }
        if !(cpu.clock_ghz.is_finite() && cpu.clock_ghz > 0.0 && cpu.clock_ghz < 10.0) {
            return Err((
                "cpu.clock-ghz",
                format!(
                    "{}: expected a clock in GHz, above 0 and below 10",
                    cpu.clock_ghz
                ),
            ));
        }
        if !(1..=2).contains(&cpu.threads) || u32::from(cpu.threads) > cpu.cores {
            return Err((
                "cpu.threads",
                format!(
                    "{}: expected 1 or 2, at most cpu.cores ({})",
                    cpu.threads, cpu.cores
                ),
            ));
        }
        if !ISA_LEVELS.contains(&cpu.isa.as_str()) {
            return Err((
                "cpu.isa",
                format!("`{}`: expected one of {}", cpu.isa, ISA_LEVELS.join(", ")),
            ));
        }
        match (self.model.precision, &self.model.recipe) {
            (Precision::Int8, None) => {
                return Err((
                    "model.recipe",
                    "expected the int8 model's recipe (`chain`, ...)".into(),
                ))
            }
            (Precision::Fp32, Some(r)) => {
                return Err((
                    "model.recipe",
                    format!("`{r}`: a float model has no recipe"),
                ))
            }
            _ => {}
        }
        if self.model.file.is_empty() || self.model.file.contains('/') {
            return Err((
                "model.file",
                format!("`{}`: expected a file name in models/", self.model.file),
            ));
        }
        self.camera
            .source
            .parse::<SourceSpec>()
            .map_err(|e| ("camera.source", e.to_string()))?;
        let camera = &self.camera;
        if camera.width == 0 || camera.height == 0 || camera.fps == 0 {
            return Err((
                "camera",
                format!(
                    "{}x{} at {} fps: expected a positive width, height and rate",
                    camera.width, camera.height, camera.fps
                ),
            ));
        }
        if !self.serial.port.starts_with("/dev/") {
            return Err((
                "serial.port",
                format!("`{}`: expected a device path under /dev/", self.serial.port),
            ));
        }
        if self.serial.baud == 0 {
            return Err(("serial.baud", "expected a positive baud rate".into()));
        }
        let e = &self.expected;
        if !(e.assumed_ipc.is_finite() && e.assumed_ipc > 0.0 && e.assumed_ipc <= 8.0) {
            return Err((
                "expected.assumed-ipc",
                format!(
                    "{}: expected instructions per cycle in (0, 8]",
                    e.assumed_ipc
                ),
            ));
        }
        if e.insns_per_frame_5_objects == 0 {
            return Err((
                "expected.insns-per-frame-5-objects",
                "expected a count above 0".into(),
            ));
        }
        let estimate = self.estimated_fps();
        if (e.estimated_fps_5_objects - estimate).abs() > 0.05 * estimate {
            return Err((
                "expected.estimated-fps-5-objects",
                format!(
                    "{}: expected the estimate from the counts, clock-ghz × 1e9 × assumed-ipc \
                     / insns-per-frame-5-objects = {estimate:.2}",
                    e.estimated_fps_5_objects
                ),
            ));
        }
        Ok(())
    }

    /// Frames a second with 5 objects, one core: the published clock
    /// times the assumed instructions per cycle, over the instructions a
    /// frame took under emulation. An estimate, not a measurement.
    pub fn estimated_fps(&self) -> f64 {
        self.cpu.clock_ghz * 1e9 * self.expected.assumed_ipc
            / self.expected.insns_per_frame_5_objects as f64
    }

    /// The settings `istnet run --board` takes.
    pub fn run_settings(&self) -> RunSettings {
        RunSettings {
            source: self.camera.source.clone(),
            mode: CameraMode {
                width: self.camera.width,
                height: self.camera.height,
                fps: self.camera.fps,
            },
            model: self.model.file.clone(),
            precision: self.model.precision,
            threads: self.cpu.threads,
            output: format!("serial:{}@{}", self.serial.port, self.serial.baud),
        }
    }
}

/// toml's messages quote the line with a caret under the value: one line
/// for ours, the message first and where last.
fn one_line(message: &str) -> String {
    let mut lines = message.lines().map(str::trim).filter(|l| !l.is_empty());
    let first = lines.next().unwrap_or_default();
    // The quoted source: `|` lines and `NN | text` lines.
    let quoted = |l: &str| {
        l.starts_with('|')
            || l.split_once(" |")
                .is_some_and(|(n, _)| n.parse::<u32>().is_ok())
    };
    let why: Vec<&str> = lines.filter(|l| !quoted(l)).collect();
    match first.strip_prefix("TOML parse error at ") {
        Some(at) if !why.is_empty() => format!("{} ({at})", why.join("; ")),
        _ => std::iter::once(first)
            .chain(why)
            .collect::<Vec<_>>()
            .join("; "),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A whole profile, every key set.
    const GOOD: &str = r#"
name = "test-board"
description = "a board for the tests"

[build]
target = "aarch64-unknown-linux-gnu"
target-cpu = "cortex-a76"
features = ["std", "model"]

[cpu]
core = "cortex-a76"
cores = 4
clock-ghz = 2.0
isa = "dotprod"
threads = 2

[model]
file = "istnet-edge-int8.onnx"
precision = "int8"
recipe = "chain"

[camera]
source = "realsense"
width = 640
height = 480
fps = 30

[serial]
port = "/dev/ttyUSB0"
baud = 921600

[expected]
how = "by hand"
insns-per-inference-fp32 = 200_000_000
insns-per-inference-int8 = 100_000_000
insns-per-frame-5-objects = 1_000_000_000
binary-bytes = 10_000_000
assumed-ipc = 1.5
estimated-fps-5-objects = 3.0
"#;

    fn file() -> &'static Path {
        Path::new("boards/test-board.toml")
    }

    /// GOOD with `from` replaced by `to` (which must be there once).
    fn with(from: &str, to: &str) -> String {
        assert_eq!(GOOD.matches(from).count(), 1, "{from}");
        GOOD.replace(from, to)
    }

    fn error(text: &str) -> BoardError {
        match Board::parse(text, file()) {
            Ok(b) => panic!("parsed: {b:?}"),
            Err(e) => {
                eprintln!("{e}");
                e
            }
        }
    }

    #[test]
    fn a_whole_profile_parses_into_its_run_settings() {
        let board = Board::parse(GOOD, file()).expect("parses");
        assert_eq!(board.build.target.triple(), "aarch64-unknown-linux-gnu");
        assert_eq!(board.cpu.threads, 2);
        // 2 GHz × 1.5 / 1e9 instructions.
        assert!((board.estimated_fps() - 3.0).abs() < 1e-12);
        let run = board.run_settings();
        assert_eq!(run.source, "realsense");
        assert_eq!(
            run.mode,
            CameraMode {
                width: 640,
                height: 480,
                fps: 30
            }
        );
        assert_eq!(run.model, "istnet-edge-int8.onnx");
        assert_eq!(run.precision, Precision::Int8);
        assert_eq!(run.output, "serial:/dev/ttyUSB0@921600");
        assert!(run.output.parse::<crate::spec::OutputSpec>().is_ok());
    }

    #[test]
    fn a_wrong_type_names_file_key_and_expectation() {
        let e = error(&with("threads = 2", "threads = \"two\""));
        assert_eq!(e.key, "cpu.threads", "{e}");
        let shown = e.to_string();
        assert!(
            shown.starts_with("board profile boards/test-board.toml: cpu.threads: "),
            "{shown}"
        );
        assert!(shown.contains("u8"), "{shown}");
        assert!(!shown.contains('\n'), "{shown}");
    }

    #[test]
    fn unknown_and_missing_keys_are_named() {
        let e = error(&with("baud = 921600", "baud = 921600\nparity = \"even\""));
        assert_eq!(e.key, "serial.parity", "{e}");
        assert!(e.why.contains("expected `port` or `baud`"), "{e}");
        assert!(e.why.contains("line 31"), "{e}");
        let e = error(&with("baud = 921600", ""));
        assert!(e.why.contains("missing field `baud`"), "{e}");
        assert_eq!(e.key, "serial", "{e}");
        let e = error(&with(
            "target = \"aarch64-unknown-linux-gnu\"",
            "target = \"riscv64\"",
        ));
        assert_eq!(e.key, "build.target", "{e}");
        assert!(
            e.why.contains("riscv64") && e.why.contains("armv7-unknown-linux-gnueabihf"),
            "{e}"
        );
    }

    #[test]
    fn values_out_of_range_are_named() {
        for (from, to, key) in [
            ("threads = 2", "threads = 3", "cpu.threads"),
            ("cores = 4", "cores = 1", "cpu.threads"),
            ("cores = 4", "cores = 0", "cpu.cores"),
            ("clock-ghz = 2.0", "clock-ghz = 0.0", "cpu.clock-ghz"),
            ("clock-ghz = 2.0", "clock-ghz = nan", "cpu.clock-ghz"),
            ("isa = \"dotprod\"", "isa = \"sve\"", "cpu.isa"),
            ("recipe = \"chain\"", "", "model.recipe"),
            (
                "precision = \"int8\"",
                "precision = \"fp32\"",
                "model.recipe",
            ),
            (
                "file = \"istnet-edge-int8.onnx\"",
                "file = \"../x.onnx\"",
                "model.file",
            ),
            (
                "source = \"realsense\"",
                "source = \"kinect\"",
                "camera.source",
            ),
            ("fps = 30", "fps = 0", "camera"),
            ("port = \"/dev/ttyUSB0\"", "port = \"COM3\"", "serial.port"),
            ("baud = 921600", "baud = 0", "serial.baud"),
            (
                "features = [\"std\", \"model\"]",
                "features = [\"std\"]",
                "build.features",
            ),
            ("name = \"test-board\"", "name = \"Other Board\"", "name"),
            (
                "assumed-ipc = 1.5",
                "assumed-ipc = -1.0",
                "expected.assumed-ipc",
            ),
            (
                "estimated-fps-5-objects = 3.0",
                "estimated-fps-5-objects = 30.0",
                "expected.estimated-fps-5-objects",
            ),
        ] {
            let e = error(&with(from, to));
            assert_eq!(e.key, key, "{from} -> {to}: {e}");
            assert!(e.to_string().contains("boards/test-board.toml"), "{e}");
        }
    }

    #[test]
    fn text_that_is_not_toml_is_an_error_for_the_file() {
        let e = error("name = \"unterminated");
        assert_eq!(e.key, "");
        assert!(e.why.contains("line 1"), "{e}");
        let e = Board::load(Path::new("boards/no-such-board.toml")).expect_err("no file");
        assert!(e.why.contains("cannot read"), "{e}");
    }

    #[cfg(feature = "model")]
    #[test]
    fn the_isa_names_are_the_kernels_levels() {
        let levels = crate::model::Level::ALL.map(|l| l.name());
        assert_eq!(ISA_LEVELS, levels);
    }
}
