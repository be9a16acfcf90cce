//! The shipped board profiles (boards/*.toml, docs/BOARDS.md): each parses,
//! the boards the design names are there, each names a shipped model whose
//! metadata says the precision and recipe the profile says, and the
//! figures agree with each other: boards that share a core share its
//! counts, and each model's count is the one for that precision.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use istnet_edge::board::{Board, Precision, Target};
use istnet_edge::model::tract_onnx::prelude::*;

fn boards_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("boards")
}

fn boards() -> BTreeMap<String, Board> {
    let mut all = BTreeMap::new();
    for entry in std::fs::read_dir(boards_dir()).expect("boards/") {
        let path = entry.expect("entry").path();
        assert_eq!(
            path.extension().and_then(|e| e.to_str()),
            Some("toml"),
            "{}: boards/ holds profiles only",
            path.display()
        );
        let board = Board::load(&path).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(
            path.file_stem().and_then(|s| s.to_str()),
            Some(board.name.as_str()),
            "{}: the name is the file's",
            path.display()
        );
        all.insert(board.name.clone(), board);
    }
    all
}

#[test]
fn the_design_s_boards_are_there_and_parse() {
    let all = boards();
    for (name, target, isa) in [
        ("raspberry-pi-5", Target::Aarch64, "dotprod"),
        ("raspberry-pi-4", Target::Aarch64, "neon"),
        ("jetson-orin-nano", Target::Aarch64, "dotprod"),
        ("rk3588", Target::Aarch64, "dotprod"),
        ("intel-n100", Target::X86_64, "avxvnni"),
        ("x86-64", Target::X86_64, "avx2"),
    ] {
        let board = all
            .get(name)
            .unwrap_or_else(|| panic!("boards/{name}.toml"));
        assert_eq!(board.build.target, target, "{name}");
        assert_eq!(board.cpu.isa, isa, "{name}");
    }
}

/// The model's metadata property `key`.
fn property(proto: &istnet_edge::model::tract_onnx::pb::ModelProto, key: &str) -> String {
    proto
        .metadata_props
        .iter()
        .find(|p| p.key == key)
        .map(|p| p.value.clone())
        .unwrap_or_else(|| panic!("metadata {key}"))
}

#[test]
fn each_board_runs_a_shipped_model_of_the_precision_and_recipe_it_names() {
    for (name, board) in boards() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("models")
            .join(&board.model.file);
        let proto = onnx()
            .proto_model_for_path(&path)
            .unwrap_or_else(|e| panic!("{name}: {}: {e}", path.display()));
        assert_eq!(
            property(&proto, "precision"),
            board.model.precision.name(),
            "{name}"
        );
        if let Some(recipe) = &board.model.recipe {
            let quantization: serde_json::Value =
                serde_json::from_str(&property(&proto, "quantization")).expect("JSON");
            assert_eq!(quantization["recipe"], recipe.as_str(), "{name}");
        }
        // Int8 on the boards whose int8 count qemu makes, those with the
        // dot-product instructions: elsewhere the float model is the
        // faster, or (the N100's AVX-VNNI) not counted (docs/BOARDS.md).
        assert_eq!(
            board.model.precision == Precision::Int8,
            board.cpu.isa == "dotprod",
            "{name}"
        );
    }
}

#[test]
fn figures_agree_across_boards_and_with_the_model_each_runs() {
    let all = boards();
    let mut by_core: BTreeMap<&str, (u64, Option<u64>)> = BTreeMap::new();
    for (name, board) in &all {
        let e = &board.expected;
        let counts = (e.insns_per_inference_fp32, e.insns_per_inference_int8);
        let first = *by_core.entry(board.cpu.core.as_str()).or_insert(counts);
        assert_eq!(first, counts, "{name}: another board on {}", board.cpu.core);
        // Five objects a frame take at least five inferences of the
        // board's model, and not ten times that.
        let one = match board.model.precision {
            Precision::Fp32 => e.insns_per_inference_fp32,
            Precision::Int8 => e
                .insns_per_inference_int8
                .unwrap_or_else(|| panic!("{name}: an int8 board without its int8 count")),
        };
        assert!(
            e.insns_per_frame_5_objects > 5 * one && e.insns_per_frame_5_objects < 10 * one,
            "{name}: {} per frame, {one} per inference",
            e.insns_per_frame_5_objects
        );
        if let Some(bytes) = e.binary_bytes {
            assert!(bytes > 1_000_000, "{name}: {bytes} bytes");
        }
        assert!(e.how.contains("cross/"), "{name}: how: {}", e.how);
    }
}
