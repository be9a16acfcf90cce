//! Test vectors written by `python -m training.export` (and
//! `training.quantize`): a directory with manifest.json (inputs and outputs
//! in graph order: name, dtype f32 or i64, shape, and for outputs of
//! quantized graphs the quantization `step` where the output has one) and
//! one raw little-endian NAME.bin per tensor.

use std::path::Path;

use anyhow::{anyhow as format_err, bail, Result};
use istnet_kernels::Isa;
use tract_onnx::prelude::*;

/// One named tensor of a vectors directory.
pub struct Named {
    pub name: String,
    pub tensor: Tensor,
    /// The quantization step of the tensor an int8 graph's output comes from.
    pub step: Option<f32>,
}

/// Inputs and expected outputs.
pub struct Vectors {
    pub inputs: Vec<Named>,
    pub outputs: Vec<Named>,
}

fn load(dir: &Path, entry: &serde_json::Value) -> Result<Named> {
    let name = entry["name"]
        .as_str()
        .ok_or_else(|| format_err!("entry without name"))?;
    let shape: Vec<usize> = entry["shape"]
        .as_array()
        .ok_or_else(|| format_err!("{name}: no shape"))?
        .iter()
        .map(|d| {
            d.as_u64()
                .map(|d| d as usize)
                .ok_or_else(|| format_err!("{name}: bad dim"))
        })
        .collect::<Result<_>>()?;
    let path = dir.join(format!("{name}.bin"));
    let bytes = std::fs::read(&path).map_err(|e| format_err!("{}: {e}", path.display()))?;
    let tensor = match entry["dtype"].as_str() {
        Some("f32") => {
            let v: Vec<f32> = bytes
                .chunks_exact(4)
                .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                .collect();
            Tensor::from_shape(&shape, &v)?
        }
        Some("i64") => {
            let v: Vec<i64> = bytes
                .chunks_exact(8)
                .map(|b| i64::from_le_bytes([b[0], b[1], b[2], b[3], b[4], b[5], b[6], b[7]]))
                .collect();
            Tensor::from_shape(&shape, &v)?
        }
        other => bail!("{name}: dtype {other:?}"),
    };
    Ok(Named {
        name: name.to_string(),
        tensor,
        step: entry["step"].as_f64().map(|s| s as f32),
    })
}

impl Vectors {
    pub fn read(dir: &Path) -> Result<Vectors> {
        let path = dir.join("manifest.json");
        let text =
            std::fs::read_to_string(&path).map_err(|e| format_err!("{}: {e}", path.display()))?;
        let manifest: serde_json::Value = serde_json::from_str(&text)?;
        let list = |kind: &str| -> Result<Vec<Named>> {
            manifest[kind]
                .as_array()
                .ok_or_else(|| format_err!("manifest: no {kind}"))?
                .iter()
                .map(|e| load(dir, e))
                .collect()
        };
        Ok(Vectors {
            inputs: list("inputs")?,
            outputs: list("outputs")?,
        })
    }
}

impl Vectors {
    /// The first object's inputs and expected outputs, `batch` times (each
    /// object's PointNet++ indices are its own, so repeating an object is
    /// a valid batch, and each copy has that object's outputs).
    pub fn repeated(&self, batch: usize) -> Result<Vectors> {
        let repeat = |named: &[Named]| -> Result<Vec<Named>> {
            named
                .iter()
                .map(|n| {
                    let one = n.tensor.slice(0, 0, 1)?;
                    let copies = vec![one; batch];
                    Ok(Named {
                        name: n.name.clone(),
                        tensor: Tensor::stack_tensors(0, &copies)?,
                        step: n.step,
                    })
                })
                .collect()
        };
        Ok(Vectors {
            inputs: repeat(&self.inputs)?,
            outputs: repeat(&self.outputs)?,
        })
    }
}

/// `path` as given where absolute, else under the workspace's root (the
/// directory `cargo` commands are run from; a test or bench runs in its
/// package's directory).
pub fn in_workspace(path: &str) -> std::path::PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../..")
        .join(path)
}

/// The facts (type and shape) of `inputs`, to type a graph with.
pub fn facts<'a>(inputs: impl IntoIterator<Item = &'a Tensor>) -> Vec<InferenceFact> {
    inputs
        .into_iter()
        .map(|t| InferenceFact::dt_shape(t.datum_type(), t.shape()))
        .collect()
}

/// The plan the crate runs (`istnet_kernels::plan_for`) for `onnx` with
/// the kernels of `isa`, typed with the shapes and types of `inputs`.
pub fn plan<'a>(
    onnx: &Path,
    inputs: impl IntoIterator<Item = &'a Tensor>,
    isa: Isa,
) -> Result<std::sync::Arc<TypedSimplePlan>> {
    istnet_kernels::plan_for(onnx, &facts(inputs), isa)
}

/// The graph's `precision` metadata property (`fp32`, `int8`).
fn precision(onnx: &Path) -> Result<String> {
    let proto = tract_onnx::onnx().proto_model_for_path(onnx)?;
    proto
        .metadata_props
        .iter()
        .find(|p| p.key == "precision")
        .map(|p| p.value.clone())
        .ok_or_else(|| format_err!("{}: no precision metadata", onnx.display()))
}

/// How far tract may be from the output `name` of the vectors. Float
/// graphs: 1e-4 from PyTorch. Int8 graphs, against ONNX Runtime on the
/// same quantized graph: the runtimes may round a requantized value to
/// neighbouring steps (ONNX Runtime rounds in float, ties to even; tract
/// in fixed point), so two quantization steps where the output is a
/// dequantized tensor ([`WORLD_STEPS`] for the world coordinates), else
/// 1 % of the output's full scale.
fn tolerance(precision: &str, name: &str, step: Option<f32>, full_scale: f32) -> f32 {
    match (precision, step) {
        ("int8", Some(step)) if name == "nocs" => WORLD_STEPS * step,
        ("int8", Some(step)) => 2.0 * step,
        ("int8", None) => 0.01 * full_scale,
        _ => 1e-4,
    }
}

/// The quantization steps the runtimes' world coordinates may differ by
/// in an int8 graph. They end the implicit transformation, whose every
/// convolution the `chain` recipe quantizes, and neighbouring steps add up
/// along it: on the trained edge model they are 5 steps apart in tract
/// and ONNX Runtime where its pose is 0.12 % of its full scale apart at
/// most.
const WORLD_STEPS: f32 = 8.0;

/// How far tract's output is from the vectors' expected one.
pub struct OutputError {
    pub name: String,
    /// Largest absolute difference.
    pub max: f32,
    /// What the graph's precision allows (`tolerance`).
    pub allowed: f32,
}

/// tract's outputs against the vectors', for a graph of `precision`.
pub struct Comparison {
    pub precision: String,
    pub outputs: Vec<OutputError>,
}

impl Comparison {
    /// An error naming every output beyond its tolerance.
    pub fn check(&self) -> Result<()> {
        let beyond: Vec<String> = self
            .outputs
            .iter()
            .filter(|e| e.max > e.allowed)
            .map(|e| {
                format!(
                    "{} differs by {:e} (allowed {:e})",
                    e.name, e.max, e.allowed
                )
            })
            .collect();
        if !beyond.is_empty() {
            bail!("{}: {}", self.precision, beyond.join(", "));
        }
        Ok(())
    }
}

/// Runs `onnx` in tract with the kernels of `isa` on the vectors' inputs
/// and compares with the expected outputs, per output.
pub fn compare(onnx: &Path, vectors: &Vectors, isa: Isa) -> Result<Comparison> {
    let precision = precision(onnx)?;
    let plan = plan(onnx, vectors.inputs.iter().map(|n| &n.tensor), isa)?;
    let inputs: TVec<TValue> = vectors
        .inputs
        .iter()
        .map(|n| n.tensor.clone().into())
        .collect();
    let outputs = plan.run(inputs)?;
    let outputs = vectors
        .outputs
        .iter()
        .zip(outputs.iter())
        .map(|(want, got)| {
            let (a, b) = (
                got.to_plain_array_view::<f32>()?,
                want.tensor.to_plain_array_view::<f32>()?,
            );
            if a.shape() != b.shape() {
                bail!(
                    "{}: shape {:?}, expected {:?}",
                    want.name,
                    a.shape(),
                    b.shape()
                );
            }
            let max = a
                .iter()
                .zip(b.iter())
                .fold(0f32, |m, (x, y)| m.max((x - y).abs()));
            let full_scale = b.iter().fold(0f32, |m, y| m.max(y.abs()));
            Ok(OutputError {
                name: want.name.clone(),
                max,
                allowed: tolerance(&precision, &want.name, want.step, full_scale),
            })
        })
        .collect::<Result<_>>()?;
    Ok(Comparison { precision, outputs })
}
