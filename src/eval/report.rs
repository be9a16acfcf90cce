//! Reports of an [`Evaluation`]: the paper's table as Markdown and the full
//! AP curves as JSON (docs/EVALUATION.md).

use std::fmt::Write as _;

use serde_json::{json, Value};

use super::{Curves, Evaluation};

/// A column of the paper's table.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Column {
    /// AP at a 3D IoU threshold (fraction).
    Iou(f64),
    /// AP at (degrees, centimetres).
    Pose(f64, f64),
}

/// The paper's columns: 3D25, 3D50, 3D75, 5°2cm, 5°5cm, 10°2cm, 10°5cm,
/// 10°10cm.
pub const PAPER_COLUMNS: [(&str, Column); 8] = [
    ("3D25", Column::Iou(0.25)),
    ("3D50", Column::Iou(0.5)),
    ("3D75", Column::Iou(0.75)),
    ("5°2cm", Column::Pose(5.0, 2.0)),
    ("5°5cm", Column::Pose(5.0, 5.0)),
    ("10°2cm", Column::Pose(10.0, 2.0)),
    ("10°5cm", Column::Pose(10.0, 5.0)),
    ("10°10cm", Column::Pose(10.0, 10.0)),
];

impl Evaluation {
    /// AP (fraction) of `curves` in `column`; `None` when undefined (a class
    /// without ground truth, or a threshold not on the grid).
    pub fn value(&self, curves: &Curves, column: Column) -> Option<f64> {
        match column {
            Column::Iou(t) => self.iou_ap(curves, t),
            Column::Pose(d, c) => self.pose_ap(curves, d, c),
        }
    }

    /// The paper's table in Markdown, AP in percent, one row per category
    /// and the mean; a heading line says which IoU made it.
    pub fn markdown(&self) -> String {
        let mut s = String::new();
        let gt: usize = self.classes.iter().map(|c| c.ground_truth).sum();
        let preds: usize = self.classes.iter().map(|c| c.predictions).sum();
        let _ = writeln!(
            s,
            "3D IoU: `{}` ({}). {} images, {gt} ground-truth objects, {preds} predictions{}.\n",
            self.mode.name(),
            self.mode.description(),
            self.images,
            if self.non_finite_predictions > 0 {
                format!(
                    " ({} with a non-finite pose, counted as misses)",
                    self.non_finite_predictions
                )
            } else {
                String::new()
            }
        );
        s.push_str("| category |");
        for (name, _) in PAPER_COLUMNS {
            let _ = write!(s, " {name} |");
        }
        s.push_str("\n|---|");
        for _ in PAPER_COLUMNS {
            s.push_str("---:|");
        }
        s.push('\n');
        let mut row = |name: &str, curves: &Curves| {
            let _ = write!(s, "| {name} |");
            for (_, col) in PAPER_COLUMNS {
                match self.value(curves, col) {
                    Some(v) => {
                        let _ = write!(s, " {:.1} |", 100.0 * v);
                    }
                    None => s.push_str(" – |"),
                }
            }
            s.push('\n');
        };
        for c in &self.classes {
            row(c.category.name(), &c.curves);
        }
        row("**mean**", &self.mean);
        s
    }

    /// Everything as JSON: counts, the grids, every class's AP curves and
    /// the mean's, and the table.
    pub fn to_json(&self) -> Value {
        let curves = |c: &Curves| {
            let pose = c.pose.as_ref().map(|p| {
                p.chunks(self.grids.centimetres.len())
                    .map(|row| row.to_vec())
                    .collect::<Vec<_>>()
            });
            json!({ "iou_ap": c.iou, "pose_ap": pose })
        };
        let table = |c: &Curves| {
            PAPER_COLUMNS
                .iter()
                .map(|(name, col)| ((*name).to_string(), json!(self.value(c, *col))))
                .collect::<serde_json::Map<_, _>>()
        };
        json!({
            "iou_mode": self.mode.name(),
            "images": self.images,
            "non_finite_predictions": self.non_finite_predictions,
            "thresholds": {
                "iou": self.grids.iou,
                "rotation_deg": self.grids.degrees,
                "translation_cm": self.grids.centimetres,
                "pose_iou": self.grids.pose_iou,
            },
            "classes": self.classes.iter().map(|c| json!({
                "category": c.category.name(),
                "ground_truth": c.ground_truth,
                "predictions": c.predictions,
                "pose_ground_truth": c.pose_ground_truth,
                "curves": curves(&c.curves),
                "table": table(&c.curves),
            })).collect::<Vec<_>>(),
            "mean": { "curves": curves(&self.mean), "table": table(&self.mean) },
        })
    }
}
