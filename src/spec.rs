//! What a command line names as a frame source or a pose output, parsed:
//! `sim[:SEED]`, `replay:DIR`, `realsense[:SERIAL]`, `oak[:MXID]` for
//! sources; `serial:PATH[@BAUD][,OPTION...]`, `file:PATH` and `-` for
//! outputs. Parsing only: opening is the caller's ([`crate::camera`],
//! [`crate::sink`]), so a typo is reported before any device is touched.

use std::fmt;
use std::path::PathBuf;
use std::str::FromStr;

use crate::sink::serial::SerialConfig;

/// A spec that does not parse: the spec as given and why.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
#[error("{spec}: {why}")]
pub struct SpecError {
    pub spec: String,
    pub why: String,
}

fn error(spec: &str, why: impl Into<String>) -> SpecError {
    SpecError {
        spec: spec.into(),
        why: why.into(),
    }
}

/// Where frames come from.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum SourceSpec {
    /// The simulator, scenes from `seed` (0 where none is given).
    Sim { seed: u64 },
    /// A recording's directory.
    Replay { dir: PathBuf },
    /// A RealSense camera, the first found or the one of this serial.
    RealSense { serial: Option<String> },
    /// A Luxonis OAK camera, the first found or the one of this MX id.
    Oak { mx_id: Option<String> },
}

impl SourceSpec {
    /// The forms a source spec takes.
    pub const EXPECTED: &'static str = "sim[:SEED], replay:DIR, realsense[:SERIAL] or oak[:MXID]";

    /// The driver's name, as recordings' provenance names it.
    pub fn kind(&self) -> &'static str {
        match self {
            SourceSpec::Sim { .. } => "sim",
            SourceSpec::Replay { .. } => "replay",
            SourceSpec::RealSense { .. } => "realsense",
            SourceSpec::Oak { .. } => "oak",
        }
    }
}

impl FromStr for SourceSpec {
    type Err = SpecError;

    fn from_str(spec: &str) -> Result<SourceSpec, SpecError> {
        let (kind, arg) = match spec.split_once(':') {
            Some((k, a)) => (k, Some(a)),
            None => (spec, None),
        };
        let id = |arg: Option<&str>| arg.filter(|a| !a.is_empty()).map(String::from);
        match kind {
            "sim" => match arg {
                None => Ok(SourceSpec::Sim { seed: 0 }),
                Some(a) => a
                    .parse()
                    .map(|seed| SourceSpec::Sim { seed })
                    .map_err(|_| error(spec, format!("seed {a:?} is not a number"))),
            },
            "replay" => match arg.filter(|a| !a.is_empty()) {
                Some(dir) => Ok(SourceSpec::Replay { dir: dir.into() }),
                None => Err(error(spec, "expected replay:DIR")),
            },
            "realsense" => Ok(SourceSpec::RealSense { serial: id(arg) }),
            "oak" => Ok(SourceSpec::Oak { mx_id: id(arg) }),
            _ => Err(error(spec, format!("expected {}", SourceSpec::EXPECTED))),
        }
    }
}

impl fmt::Display for SourceSpec {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            SourceSpec::Sim { seed } => write!(f, "sim:{seed}"),
            SourceSpec::Replay { dir } => write!(f, "replay:{}", dir.display()),
            SourceSpec::RealSense { serial: None } => f.write_str("realsense"),
            SourceSpec::RealSense { serial: Some(s) } => write!(f, "realsense:{s}"),
            SourceSpec::Oak { mx_id: None } => f.write_str("oak"),
            SourceSpec::Oak { mx_id: Some(m) } => write!(f, "oak:{m}"),
        }
    }
}

/// Where poses go.
#[derive(Clone, Debug, PartialEq)]
pub enum OutputSpec {
    /// A serial port ([`SerialConfig::parse`]).
    Serial(SerialConfig),
    /// Protocol bytes to a file, created or truncated.
    File(PathBuf),
    /// Protocol bytes to standard output.
    Stdout,
    /// One JSON object per pose, to a file or standard output (`istnet
    /// run` only: other commands send protocol bytes).
    JsonLines(Option<PathBuf>),
}

impl OutputSpec {
    /// The forms an output spec takes.
    pub const EXPECTED: &'static str =
        "serial:PORT[@BAUD][,OPTION...], file:PATH, - (stdout) or jsonl[:FILE]";
}

impl FromStr for OutputSpec {
    type Err = SpecError;

    fn from_str(spec: &str) -> Result<OutputSpec, SpecError> {
        if spec == "-" {
            return Ok(OutputSpec::Stdout);
        }
        if let Some(path) = spec.strip_prefix("file:") {
            return match path {
                "" => Err(error(spec, "expected file:PATH")),
                _ => Ok(OutputSpec::File(path.into())),
            };
        }
        if spec == "jsonl" {
            return Ok(OutputSpec::JsonLines(None));
        }
        if let Some(path) = spec.strip_prefix("jsonl:") {
            return match path {
                "" => Err(error(spec, "expected jsonl:FILE")),
                _ => Ok(OutputSpec::JsonLines(Some(path.into()))),
            };
        }
        if spec.starts_with("serial:") {
            return SerialConfig::parse(spec)
                .map(OutputSpec::Serial)
                .map_err(|why| error(spec, why));
        }
        Err(error(spec, format!("expected {}", OutputSpec::EXPECTED)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sources_parse_and_print_back() {
        for (spec, want) in [
            ("sim", SourceSpec::Sim { seed: 0 }),
            ("sim:42", SourceSpec::Sim { seed: 42 }),
            (
                "replay:tests/fixtures/sim_test_8",
                SourceSpec::Replay {
                    dir: "tests/fixtures/sim_test_8".into(),
                },
            ),
            ("realsense", SourceSpec::RealSense { serial: None }),
            ("realsense:", SourceSpec::RealSense { serial: None }),
            (
                "realsense:123622270811",
                SourceSpec::RealSense {
                    serial: Some("123622270811".into()),
                },
            ),
            (
                "oak:18443010D1",
                SourceSpec::Oak {
                    mx_id: Some("18443010D1".into()),
                },
            ),
        ] {
            let got: SourceSpec = spec.parse().expect(spec);
            assert_eq!(got, want, "{spec}");
            assert_eq!(got.to_string().parse::<SourceSpec>(), Ok(want));
        }
    }

    #[test]
    fn bad_sources_say_what_and_why() {
        for (spec, why) in [
            ("sim:x", "seed \"x\" is not a number"),
            ("sim:-1", "is not a number"),
            ("replay", "expected replay:DIR"),
            ("replay:", "expected replay:DIR"),
            ("kinect", "expected sim[:SEED]"),
            ("", "expected sim[:SEED]"),
        ] {
            let e = spec.parse::<SourceSpec>().expect_err(spec);
            assert_eq!(e.spec, spec);
            assert!(e.to_string().contains(why), "{spec}: {e}");
        }
    }

    #[test]
    fn outputs_parse() {
        assert_eq!("-".parse::<OutputSpec>(), Ok(OutputSpec::Stdout));
        assert_eq!(
            "jsonl".parse::<OutputSpec>(),
            Ok(OutputSpec::JsonLines(None))
        );
        assert_eq!(
            "jsonl:poses.jsonl".parse::<OutputSpec>(),
            Ok(OutputSpec::JsonLines(Some("poses.jsonl".into())))
        );
        assert!("jsonl:".parse::<OutputSpec>().is_err());
        assert_eq!(
            "file:/tmp/poses.bin".parse::<OutputSpec>(),
            Ok(OutputSpec::File("/tmp/poses.bin".into()))
        );
        let Ok(OutputSpec::Serial(c)) = "serial:/dev/ttyUSB0@115200,even".parse::<OutputSpec>()
        else {
            panic!("a serial spec");
        };
        assert_eq!((c.path.as_str(), c.baud_rate), ("/dev/ttyUSB0", 115_200));
        assert_eq!(c.parity, serialport::Parity::Even);
        for (spec, why) in [
            ("file:", "expected file:PATH"),
            ("serial:/dev/ttyS0@fast", "baud rate `fast`"),
            ("/dev/ttyUSB0", "expected serial:PORT"),
            ("tcp:1.2.3.4", "expected serial:PORT"),
        ] {
            let e = spec.parse::<OutputSpec>().expect_err(spec);
            assert!(e.to_string().contains(why), "{spec}: {e}");
        }
    }
}
