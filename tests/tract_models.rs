//! The exported IST-Net graphs run in tract and give PyTorch's outputs
//! within 1e-4; their int8 forms give ONNX Runtime's outputs of the same
//! quantized graph within two quantization steps (`vectors::tolerance`),
//! for the vectors' objects and for a batch of five copies of the first (on
//! one thread and on two). Needs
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

use std::path::PathBuf;

use istnet_edge::model::kernels::on_two_threads;

#[path = "support/vectors.rs"]
mod vectors;

#[test]
#[ignore = "needs models exported by training/ (see the file's first comment)"]
fn exported_models_match_pytorch_in_tract() {
    let dir = PathBuf::from(std::env::var("ISTNET_MODELS").unwrap_or("target/models".into()));
    assert!(
        check_models(&dir) > 0,
        "no .onnx files in {}",
        dir.display()
    );
}

#[test]
fn shipped_models_match_pytorch_in_tract() {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("models");
    assert!(
        check_models(&dir) > 0,
        "no .onnx files in {}",
        dir.display()
    );
}

/// Checks every ONNX file of `dir` against its vectors; returns how many.
fn check_models(dir: &std::path::Path) -> usize {
    let mut checked = 0;
    for entry in std::fs::read_dir(dir).unwrap_or_else(|e| panic!("{}: {e}", dir.display())) {
        let path = entry.expect("dir entry").path();
        if path.extension().is_none_or(|e| e != "onnx") {
            continue;
        }
        let vectors_dir = path.with_extension("vectors");
        let v = vectors::Vectors::read(&vectors_dir)
            .unwrap_or_else(|e| panic!("{}: {e}", vectors_dir.display()));
        // The vectors' objects, then a batch of five copies of the first
        // (the crate's kernels take a batch axis), on one thread and on
        // two (the kernels split their work).
        let five = v
            .repeated(5)
            .unwrap_or_else(|e| panic!("{}: {e:?}", vectors_dir.display()));
        let cases = [
            (&v, 1, "the vectors"),
            (&five, 1, "a batch of five"),
            (&five, 2, "a batch of five on two threads"),
        ];
        for (v, threads, what) in cases {
            let compare = || vectors::compare(&path, v);
            let compared = if threads > 1 {
                on_two_threads(compare)
            } else {
                compare()
            };
            compared
                .and_then(|c| c.check())
                .unwrap_or_else(|e| panic!("{} ({what}): {e:?}", path.display()));
        }
        checked += 1;
    }
    checked
}
