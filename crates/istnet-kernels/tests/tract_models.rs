//! The exported IST-Net graphs run in tract and give PyTorch's outputs
//! within 1e-4; their int8 forms give ONNX Runtime's outputs of the same
//! quantized graph within two quantization steps (`vectors::tolerance`),
//! for the vectors' objects and for a batch of five copies of the first (on
//! one thread and on two), with the kernels of every instruction-set level
//! this CPU runs (`Isa::supported`; only the one `ISTNET_ISA` names where
//! it is set). Needs
//! the files `python -m training.export` and `training.quantize` write (ONNX
//! and test vectors), so it is ignored by default; .ci/run makes them and
//! runs it on x86_64 (edge and paper) and under qemu on aarch64 (edge):
//!
//! `training/.venv/bin/python -m training.export --out target/models`
//! `training/.venv/bin/python -m training.quantize target/models/istnet-*.onnx`
//! `ISTNET_MODELS=target/models cargo test --release --test tract_models -- --ignored`
//!
//! The trained model shipped in models/ is checked the same way against
//! its committed vectors, always.

use istnet_kernels::{on_two_threads, Isa};

#[path = "support/vectors.rs"]
mod vectors;

/// The models `ISTNET_MODELS` names (default target/models).
fn exported() -> std::path::PathBuf {
    vectors::in_workspace(&std::env::var("ISTNET_MODELS").unwrap_or("target/models".into()))
}

#[test]
#[ignore = "needs models exported by training/ (see the file's first comment)"]
fn exported_models_match_pytorch_in_tract() {
    check_models(&exported(), Batches::No);
}

#[test]
#[ignore = "needs models exported by training/ (see the file's first comment)"]
fn exported_models_in_batches_match_pytorch_in_tract() {
    check_models(&exported(), Batches::Yes);
}

#[test]
fn shipped_models_match_pytorch_in_tract() {
    check_models(&vectors::in_workspace("models"), Batches::No);
}

#[test]
fn shipped_models_in_batches_match_pytorch_in_tract() {
    check_models(&vectors::in_workspace("models"), Batches::Yes);
}

/// Which inputs a check runs: the vectors' objects, or a batch of five
/// copies of the first (the kernels take a batch axis) on one thread and
/// on two (the kernels split their work).
#[derive(Clone, Copy, PartialEq)]
enum Batches {
    No,
    Yes,
}

/// The levels checked: the one `ISTNET_ISA` names, else every level this
/// CPU runs.
fn levels() -> Vec<Isa> {
    match std::env::var_os(istnet_kernels::ISTNET_ISA) {
        Some(_) => vec![Isa::from_env().unwrap_or_else(|e| panic!("{e}"))],
        None => Isa::supported(),
    }
}

/// Checks every ONNX file of `dir` against its vectors, at least one.
fn check_models(dir: &std::path::Path, batches: Batches) {
    let mut checked = 0;
    for entry in std::fs::read_dir(dir).unwrap_or_else(|e| panic!("{}: {e}", dir.display())) {
        let path = entry.expect("dir entry").path();
        if path.extension().is_none_or(|e| e != "onnx") {
            continue;
        }
        let vectors_dir = path.with_extension("vectors");
        let v = vectors::Vectors::read(&vectors_dir)
            .unwrap_or_else(|e| panic!("{}: {e}", vectors_dir.display()));
        let five = v
            .repeated(5)
            .unwrap_or_else(|e| panic!("{}: {e:?}", vectors_dir.display()));
        let cases = match batches {
            Batches::No => vec![(&v, 1, "the vectors")],
            Batches::Yes => vec![
                (&five, 1, "a batch of five"),
                (&five, 2, "a batch of five on two threads"),
            ],
        };
        for isa in levels() {
            for &(v, threads, what) in &cases {
                let compare = || vectors::compare(&path, v, isa);
                let compared = if threads > 1 {
                    on_two_threads(compare)
                } else {
                    compare()
                };
                compared
                    .and_then(|c| c.check())
                    .unwrap_or_else(|e| panic!("{} at {isa} ({what}): {e:?}", path.display()));
            }
            println!("{}: within tolerance at {isa}", path.display());
        }
        checked += 1;
    }
    assert!(checked > 0, "no .onnx files in {}", dir.display());
}
