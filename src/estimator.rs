//! The network at run time: an exported IST-Net ONNX file (training/export.py)
//! checked, made into tract plans once, and run on the prepared objects of
//! a frame.
//!
//! - **Load** ([`Estimator::load`]): the file's metadata (configuration,
//!   N, S, categories, colour normalisation, PointNet++ levels, precision)
//!   becomes a [`ModelInfo`]; its inputs must be the ones that metadata
//!   implies, by name, element type and shape, in order, and its outputs
//!   must include `rotation`, `translation` and `size`. Anything else is
//!   refused with a [`ModelError`] naming the file and what is wrong.
//! - **Plans**: one per batch size, powers of two up to
//!   [`EstimatorOptions::max_batch`], each with its own state and input
//!   tensors, kept for the estimator's life.
//! - **A frame**: [`Estimator::clear`], one [`Estimator::push`] per
//!   prepared object (its inputs are staged in buffers that grow only when
//!   a frame has more objects than any before), then [`Estimator::run`]:
//!   the objects in batches of the largest sizes that fit (5 = 4 + 1),
//!   written into the plans' input tensors in place, on one thread or two
//!   ([`Threads`]). The raw outputs come back as [`Estimate`]s, in push
//!   order; [`crate::post`] makes them poses.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use crate::model::tract_onnx::pb::{tensor_proto::DataType, type_proto, ModelProto};
use crate::model::tract_onnx::prelude::*;
use crate::model::Isa;
use crate::pose::Category;
use crate::prep::{Level, Prep, PrepConfig};

/// Why a model file was refused, or a run failed.
#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    #[error("{path}: cannot read the model: {why}")]
    Read { path: PathBuf, why: String },
    #[error("{path}: not an ONNX model ({why})")]
    NotOnnx { path: PathBuf, why: String },
    #[error("{path}: metadata `{key}`: {why}")]
    Metadata {
        path: PathBuf,
        key: &'static str,
        why: String,
    },
    #[error("{path}: {why}")]
    Signature { path: PathBuf, why: String },
    #[error("{path}: making the tract plan: {why}")]
    Plan { path: PathBuf, why: String },
    #[error("running the model on {objects} objects: {why}")]
    Run { objects: usize, why: String },
}

/// What a model file says about itself (its metadata properties).
#[derive(Clone, Debug, PartialEq)]
pub struct ModelInfo {
    pub path: PathBuf,
    /// `edge` or `paper` (training/config.py).
    pub config: String,
    /// `fp32` or `int8`.
    pub precision: String,
    /// What the weights are (`trained`, or the seed of a random model).
    pub weights: String,
    /// N, S, the PointNet++ levels and the colour normalisation.
    pub prep: PrepConfig,
}

/// How the estimator runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct EstimatorOptions {
    /// The largest batch: plans are made for the powers of two up to it.
    pub max_batch: usize,
    pub threads: Threads,
    /// The kernels' instruction-set level.
    pub isa: Isa,
}

impl Default for EstimatorOptions {
    /// Batches of 1, 2 and 4 on one thread, at the level `ISTNET_ISA`
    /// names or else the best this CPU runs.
    fn default() -> Self {
        EstimatorOptions {
            max_batch: 4,
            threads: Threads::One,
            isa: Isa::from_env().unwrap_or_else(|_| Isa::best()),
        }
    }
}

/// One thread, or two: the calling thread and the kernels' helper
/// ([`crate::model::on_two_threads`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Threads {
    One,
    Two,
}

/// One object's raw outputs: canonical → camera rotation (row-major),
/// translation and box size in metres, camera frame.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Estimate {
    pub rotation: [[f32; 3]; 3],
    pub translation: [f32; 3],
    pub size: [f32; 3],
}

/// Where an input's values come from in a [`Prep`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Field {
    Rgb,
    Choose,
    Points,
    Category,
    Centroids(usize),
    Group(usize, usize),
    NnIdx(usize),
    NnWeight(usize),
}

/// One graph input: its name, source, element type and per-object shape.
#[derive(Clone, Debug)]
struct Input {
    name: String,
    field: Field,
    float: bool,
    dims: Vec<usize>,
}

impl Input {
    fn len(&self) -> usize {
        self.dims.iter().product()
    }
}

/// The inputs a graph of this preparation takes, in the export's order.
fn inputs_of(prep: &PrepConfig) -> Vec<Input> {
    let (n, s) = (prep.n_points, prep.crop);
    let input = |name: String, field, float, dims: Vec<usize>| Input {
        name,
        field,
        float,
        dims,
    };
    let mut inputs = vec![
        input("rgb".into(), Field::Rgb, true, vec![3, s, s]),
        input("choose".into(), Field::Choose, false, vec![n]),
        input("points".into(), Field::Points, true, vec![n, 3]),
        input("category".into(), Field::Category, false, vec![]),
    ];
    for (l, level) in prep.levels.iter().enumerate() {
        inputs.push(input(
            format!("sa{l}_centroids"),
            Field::Centroids(l),
            false,
            vec![level.npoint],
        ));
        for (k, &nsample) in level.nsamples.iter().enumerate() {
            inputs.push(input(
                format!("sa{l}_group{k}"),
                Field::Group(l, k),
                false,
                vec![level.npoint, nsample],
            ));
        }
    }
    let sizes: Vec<usize> = std::iter::once(n)
        .chain(prep.levels.iter().map(|l| l.npoint))
        .collect();
    for (i, &m) in sizes[..prep.levels.len()].iter().enumerate() {
        inputs.push(input(
            format!("fp{i}_nn_idx"),
            Field::NnIdx(i),
            false,
            vec![m, 3],
        ));
        inputs.push(input(
            format!("fp{i}_nn_weight"),
            Field::NnWeight(i),
            true,
            vec![m, 3],
        ));
    }
    inputs
}

/// The outputs the estimator reads, by name.
const OUTPUTS: [&str; 3] = ["rotation", "translation", "size"];

/// Staged values of one input for every pushed object, object after
/// object.
#[derive(Debug)]
enum Staged {
    F32(Vec<f32>),
    I64(Vec<i64>),
}

/// One batch size's plan, state and input tensors.
struct Batch {
    size: usize,
    state: TypedSimpleState,
    inputs: Vec<Arc<Tensor>>,
    /// Graph output index of rotation, translation, size.
    outputs: [usize; 3],
}

/// An exported model, made into plans, and the staged objects of a frame.
pub struct Estimator {
    info: ModelInfo,
    options: EstimatorOptions,
    inputs: Vec<Input>,
    batches: Vec<Batch>,
    staged: Vec<Staged>,
    objects: usize,
    estimates: Vec<Estimate>,
}

impl std::fmt::Debug for Estimator {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Estimator")
            .field("info", &self.info)
            .field("options", &self.options)
            .field("objects", &self.objects)
            .finish_non_exhaustive()
    }
}

/// Objects the staging buffers hold before they first grow.
const STAGED_OBJECTS: usize = 8;

impl Estimator {
    /// Reads and checks `path`, then makes its plans (the slow part of
    /// starting: tract optimises the graph once per batch size).
    pub fn load(path: &Path, options: EstimatorOptions) -> Result<Estimator, ModelError> {
        let proto = read_proto(path)?;
        let info = model_info(path, &proto)?;
        let inputs = inputs_of(&info.prep);
        let outputs = check_signature(path, &proto, &inputs)?;
        let max_batch = options.max_batch.max(1);
        let sizes =
            std::iter::successors(Some(1usize), |&b| Some(b * 2)).take_while(|&b| b <= max_batch);
        let mut batches = Vec::new();
        for size in sizes {
            batches.push(make_batch(path, &inputs, size, outputs, options.isa)?);
        }
        // Largest first: `run` takes the largest batch that fits.
        batches.reverse();
        let staged = inputs
            .iter()
            .map(|i| {
                let cap = i.len() * STAGED_OBJECTS;
                if i.float {
                    Staged::F32(Vec::with_capacity(cap))
                } else {
                    Staged::I64(Vec::with_capacity(cap))
                }
            })
            .collect();
        Ok(Estimator {
            info,
            options: EstimatorOptions {
                max_batch,
                ..options
            },
            inputs,
            batches,
            staged,
            objects: 0,
            estimates: Vec::with_capacity(STAGED_OBJECTS),
        })
    }

    pub fn info(&self) -> &ModelInfo {
        &self.info
    }

    pub fn options(&self) -> EstimatorOptions {
        self.options
    }

    /// Forgets the staged objects: the start of a frame.
    pub fn clear(&mut self) {
        self.objects = 0;
        for s in &mut self.staged {
            match s {
                Staged::F32(v) => v.clear(),
                Staged::I64(v) => v.clear(),
            }
        }
    }

    /// Objects staged since [`clear`](Self::clear).
    pub fn staged(&self) -> usize {
        self.objects
    }

    /// Stages the object `prep` has just prepared (its inputs and
    /// indices), of `category`. `prep` must be of this model's
    /// configuration ([`ModelInfo::prep`]).
    pub fn push(&mut self, prep: &Prep, category: Category) {
        for (input, staged) in self.inputs.iter().zip(&mut self.staged) {
            let idx = prep.indices();
            let as_i64 = |v: &mut Vec<i64>, xs: &[u32]| v.extend(xs.iter().map(|&x| x as i64));
            match (staged, input.field) {
                (Staged::F32(v), Field::Rgb) => v.extend_from_slice(prep.rgb()),
                (Staged::F32(v), Field::Points) => v.extend(prep.points().iter().flatten()),
                (Staged::F32(v), Field::NnWeight(i)) => v.extend_from_slice(idx.nn_weight(i)),
                (Staged::I64(v), Field::Choose) => as_i64(v, prep.choose()),
                (Staged::I64(v), Field::Category) => v.push(category.index() as i64),
                (Staged::I64(v), Field::Centroids(l)) => as_i64(v, idx.centroids(l)),
                (Staged::I64(v), Field::Group(l, s)) => as_i64(v, idx.group(l, s)),
                (Staged::I64(v), Field::NnIdx(i)) => as_i64(v, idx.nn_idx(i)),
                // `inputs_of` pairs each field with its element type.
                _ => {}
            }
        }
        self.objects += 1;
    }

    /// Writes the staged objects' inputs as a vectors directory
    /// (`manifest.json` and a raw little-endian `NAME.bin` per input, the
    /// layout training/export.py reads), for running them elsewhere.
    pub fn write_staged(&self, dir: &Path) -> std::io::Result<()> {
        std::fs::create_dir_all(dir)?;
        let mut entries = Vec::new();
        for (input, staged) in self.inputs.iter().zip(&self.staged) {
            let (dtype, bytes): (&str, Vec<u8>) = match staged {
                Staged::F32(v) => ("f32", v.iter().flat_map(|x| x.to_le_bytes()).collect()),
                Staged::I64(v) => ("i64", v.iter().flat_map(|x| x.to_le_bytes()).collect()),
            };
            std::fs::write(dir.join(format!("{}.bin", input.name)), bytes)?;
            let shape: Vec<usize> = std::iter::once(self.objects)
                .chain(input.dims.iter().copied())
                .collect();
            entries.push(serde_json::json!({"name": input.name, "dtype": dtype, "shape": shape}));
        }
        let manifest = serde_json::json!({"inputs": entries, "outputs": []});
        std::fs::write(dir.join("manifest.json"), format!("{manifest:#}\n"))
    }

    /// Runs the network on every staged object; their estimates in push
    /// order.
    pub fn run(&mut self) -> Result<&[Estimate], ModelError> {
        self.estimates.clear();
        let total = self.objects;
        let mut start = 0;
        while start < total {
            let left = total - start;
            // The batches run largest first and always include 1.
            let Some(b) = self.batches.iter().position(|b| b.size <= left) else {
                break;
            };
            let size = self.batches[b].size;
            self.run_batch(b, start).map_err(|e| ModelError::Run {
                objects: size,
                why: format!("{e:#}"),
            })?;
            start += size;
        }
        Ok(&self.estimates)
    }

    fn run_batch(&mut self, b: usize, start: usize) -> TractResult<()> {
        let batch = &mut self.batches[b];
        let size = batch.size;
        let state = &mut batch.state;
        for (k, ((input, staged), tensor)) in self
            .inputs
            .iter()
            .zip(&self.staged)
            .zip(&mut batch.inputs)
            .enumerate()
        {
            let range = start * input.len()..(start + size) * input.len();
            // In place: the last run released it (a copy only if a value
            // of that run still held it).
            let mut plain = Arc::make_mut(tensor).try_as_plain_ram_mut()?;
            match staged {
                Staged::F32(v) => plain.as_slice_mut::<f32>()?.copy_from_slice(&v[range]),
                Staged::I64(v) => plain.as_slice_mut::<i64>()?.copy_from_slice(&v[range]),
            }
            // One input at a time, not `run`'s vector of all of them: no
            // allocation here.
            state.set_input(k, TValue::from_const(tensor.clone()))?;
        }
        match self.options.threads {
            Threads::One => state.exec()?,
            Threads::Two => crate::model::on_two_threads(|| state.exec())?,
        }
        let outputs = state.outputs()?;
        state.reset_turn()?;
        let [r, t, s] = batch.outputs.map(|o| outputs.get(o));
        let (Some(r), Some(t), Some(s)) = (r, t, s) else {
            anyhow::bail!("the plan gave {} outputs", outputs.len());
        };
        let (r, t, s) = (
            r.try_as_plain_ram()?,
            t.try_as_plain_ram()?,
            s.try_as_plain_ram()?,
        );
        let (r, t, s) = (
            r.as_slice::<f32>()?,
            t.as_slice::<f32>()?,
            s.as_slice::<f32>()?,
        );
        if r.len() != size * 9 || t.len() != size * 3 || s.len() != size * 3 {
            anyhow::bail!(
                "outputs of {}, {} and {} values for {size} objects",
                r.len(),
                t.len(),
                s.len()
            );
        }
        for i in 0..size {
            let mut e = Estimate::default();
            for (row, values) in e.rotation.iter_mut().zip(r[i * 9..].chunks_exact(3)) {
                row.copy_from_slice(values);
            }
            e.translation.copy_from_slice(&t[i * 3..i * 3 + 3]);
            e.size.copy_from_slice(&s[i * 3..i * 3 + 3]);
            self.estimates.push(e);
        }
        Ok(())
    }
}

/// The shipped model: models/istnet-edge.onnx under the working
/// directory, else in a folder above the running binary (a checkout's
/// target/release/istnet finds the checkout's models/).
pub fn shipped_model() -> PathBuf {
    shipped("istnet-edge.onnx")
}

/// The shipped int8 model, models/istnet-edge-int8.onnx (found as
/// [`shipped`] finds files).
pub fn shipped_int8_model() -> PathBuf {
    shipped("istnet-edge-int8.onnx")
}

/// The shipped model `istnet run` takes without `--model`, and why: the
/// int8 one where the kernels' integer products outrun the float ones
/// (`Isa::int8_products`: aarch64 with the dot-product instructions, x86
/// with AVX-512 VNNI, AVX-VNNI or AVX2 alone), the float one elsewhere
/// (x86 with AVX-512 and no VNNI, whose float tiles are twice as wide,
/// and the Cortex-A72, which has no dot product). Both keep the same
/// accuracy (models/MODEL_CARD.md, "int8").
pub fn default_model(isa: Isa) -> (PathBuf, &'static str) {
    if isa.int8_products() {
        (
            shipped_int8_model(),
            "int8: the kernels' integer products outrun float ones on this CPU",
        )
    } else {
        (
            shipped_model(),
            "float: the kernels' integer products do not outrun float ones at this level",
        )
    }
}

/// models/FILE under the working directory, else in a folder above the
/// running binary (not cargo's `target/`, where exported test models lie).
pub fn shipped(file: &str) -> PathBuf {
    let name = Path::new("models").join(file);
    if name.is_file() {
        return name;
    }
    std::env::current_exe()
        .ok()
        .and_then(|exe| {
            exe.ancestors()
                .skip(1)
                .filter(|d| d.file_name().is_none_or(|n| n != "target"))
                .map(|d| d.join(&name))
                .find(|p| p.is_file())
        })
        .unwrap_or(name)
}

pub(crate) fn read_proto(path: &Path) -> Result<ModelProto, ModelError> {
    if let Err(e) = std::fs::metadata(path) {
        return Err(ModelError::Read {
            path: path.into(),
            why: e.to_string(),
        });
    }
    onnx()
        .proto_model_for_path(path)
        .map_err(|e| ModelError::NotOnnx {
            path: path.into(),
            why: format!("{e:#}"),
        })
}

/// The metadata property `key`.
pub(crate) fn property<'a>(
    path: &Path,
    proto: &'a ModelProto,
    key: &'static str,
) -> Result<&'a str, ModelError> {
    proto
        .metadata_props
        .iter()
        .find(|p| p.key == key)
        .map(|p| p.value.as_str())
        .ok_or_else(|| ModelError::Metadata {
            path: path.into(),
            key,
            why: "missing (not a model training/export.py wrote?)".into(),
        })
}

#[derive(serde::Deserialize)]
struct LevelProperty {
    npoint: usize,
    radii: Vec<f64>,
    nsamples: Vec<usize>,
}

fn model_info(path: &Path, proto: &ModelProto) -> Result<ModelInfo, ModelError> {
    let bad = |key: &'static str, why: String| ModelError::Metadata {
        path: path.into(),
        key,
        why,
    };
    let get = |key| property(path, proto, key);
    let number = |key: &'static str| -> Result<usize, ModelError> {
        let v = get(key)?;
        v.parse()
            .ok()
            .filter(|&n| n > 0)
            .ok_or_else(|| bad(key, format!("{v:?} is not a positive integer")))
    };
    let triple = |key: &'static str| -> Result<[f32; 3], ModelError> {
        let v = get(key)?;
        let xs: Vec<f32> = v
            .split(',')
            .map(|x| x.trim().parse::<f32>())
            .collect::<Result<_, _>>()
            .map_err(|_| bad(key, format!("{v:?} is not three numbers")))?;
        match <[f32; 3]>::try_from(xs) {
            Ok(t)
                if t.iter().all(|x| x.is_finite())
                    && (key != "rgb_std" || t.iter().all(|&x| x > 0.0)) =>
            {
                Ok(t)
            }
            _ => Err(bad(key, format!("{v:?} is not three usable numbers"))),
        }
    };
    let categories = get("categories")?;
    let expected: Vec<&str> = Category::ALL.iter().map(|c| c.name()).collect();
    if categories.split(',').ne(expected.iter().copied()) {
        return Err(bad(
            "categories",
            format!("{categories:?}, expected {:?}", expected.join(",")),
        ));
    }
    let precision = get("precision")?;
    if !matches!(precision, "fp32" | "int8") {
        return Err(bad(
            "precision",
            format!("{precision:?}, expected fp32 or int8"),
        ));
    }
    let pointnet = get("pointnet")?;
    let levels: Vec<LevelProperty> = serde_json::from_str(pointnet)
        .map_err(|e| bad("pointnet", format!("not a list of levels: {e}")))?;
    let prep = PrepConfig {
        n_points: number("n_points")?,
        crop: number("crop")?,
        levels: levels
            .into_iter()
            .map(|l| Level {
                npoint: l.npoint,
                radii: l.radii,
                nsamples: l.nsamples,
            })
            .collect(),
        rgb_mean: triple("rgb_mean")?,
        rgb_std: triple("rgb_std")?,
    };
    prep.validate().map_err(|why| bad("pointnet", why))?;
    Ok(ModelInfo {
        path: path.into(),
        config: get("config")?.to_string(),
        precision: precision.to_string(),
        weights: get("weights").unwrap_or("unknown").to_string(),
        prep,
    })
}

/// Checks the graph's inputs against `inputs` and finds the outputs the
/// estimator reads; their indices among the graph's outputs.
fn check_signature(
    path: &Path,
    proto: &ModelProto,
    inputs: &[Input],
) -> Result<[usize; 3], ModelError> {
    let refuse = |why: String| ModelError::Signature {
        path: path.into(),
        why,
    };
    let graph = proto
        .graph
        .as_ref()
        .ok_or_else(|| refuse("no graph".into()))?;
    let initialisers: Vec<&str> = graph.initializer.iter().map(|t| t.name.as_str()).collect();
    let declared: Vec<_> = graph
        .input
        .iter()
        .filter(|i| !initialisers.contains(&i.name.as_str()))
        .collect();
    if declared.len() != inputs.len() {
        return Err(refuse(format!(
            "{} inputs, expected {} for its metadata ({} ...)",
            declared.len(),
            inputs.len(),
            inputs
                .iter()
                .take(4)
                .map(|i| i.name.as_str())
                .collect::<Vec<_>>()
                .join(", ")
        )));
    }
    for (k, (got, want)) in declared.iter().zip(inputs).enumerate() {
        if got.name != want.name {
            return Err(refuse(format!(
                "input {k} is `{}`, expected `{}`",
                got.name, want.name
            )));
        }
        let Some(type_proto::Value::TensorType(t)) =
            got.r#type.as_ref().and_then(|t| t.value.as_ref())
        else {
            return Err(refuse(format!("input `{}` is not a tensor", got.name)));
        };
        let dtype = if want.float {
            DataType::Float
        } else {
            DataType::Int64
        };
        if t.elem_type != dtype as i32 {
            return Err(refuse(format!(
                "input `{}` has element type {}, expected {}",
                got.name,
                DataType::try_from(t.elem_type)
                    .map_or("unknown".into(), |d| d.as_str_name().to_lowercase()),
                dtype.as_str_name().to_lowercase()
            )));
        }
        let dims: Vec<Option<i64>> = t
            .shape
            .as_ref()
            .map(|s| {
                s.dim
                    .iter()
                    .map(|d| match d.value {
                        Some(crate::model::tract_onnx::pb::tensor_shape_proto::dimension::Value::DimValue(v)) => Some(v),
                        _ => None,
                    })
                    .collect()
            })
            .unwrap_or_default();
        let fits = dims.len() == want.dims.len() + 1
            && dims[1..]
                .iter()
                .zip(&want.dims)
                .all(|(&g, &w)| g == Some(w as i64));
        if !fits {
            let show = |d: &Option<i64>| d.map_or("?".into(), |v| v.to_string());
            return Err(refuse(format!(
                "input `{}` has shape [{}], expected [batch, {}]",
                got.name,
                dims.iter().map(show).collect::<Vec<_>>().join(", "),
                want.dims
                    .iter()
                    .map(|d| d.to_string())
                    .collect::<Vec<_>>()
                    .join(", ")
            )));
        }
    }
    let mut found = [0; 3];
    for (slot, name) in found.iter_mut().zip(OUTPUTS) {
        *slot = graph
            .output
            .iter()
            .position(|o| o.name == name)
            .ok_or_else(|| refuse(format!("no output `{name}`")))?;
    }
    Ok(found)
}

fn make_batch(
    path: &Path,
    inputs: &[Input],
    size: usize,
    outputs: [usize; 3],
    isa: Isa,
) -> Result<Batch, ModelError> {
    let plan_error = |e: anyhow::Error| ModelError::Plan {
        path: path.into(),
        why: format!("batch of {size}: {e:#}"),
    };
    let shapes: Vec<Vec<usize>> = inputs
        .iter()
        .map(|i| {
            std::iter::once(size)
                .chain(i.dims.iter().copied())
                .collect()
        })
        .collect();
    let facts: Vec<InferenceFact> = inputs
        .iter()
        .zip(&shapes)
        .map(|(i, shape)| {
            let dt = if i.float {
                f32::datum_type()
            } else {
                i64::datum_type()
            };
            InferenceFact::dt_shape(dt, shape)
        })
        .collect();
    let plan = crate::model::plan_for(path, &facts, isa).map_err(plan_error)?;
    let state = TypedSimpleState::new(&plan).map_err(plan_error)?;
    let tensors = inputs
        .iter()
        .zip(&shapes)
        .map(|(i, shape)| {
            let t = if i.float {
                Tensor::zero::<f32>(shape)
            } else {
                Tensor::zero::<i64>(shape)
            };
            t.map(Arc::new)
        })
        .collect::<TractResult<Vec<_>>>()
        .map_err(plan_error)?;
    Ok(Batch {
        size,
        state,
        inputs: tensors,
        outputs,
    })
}
