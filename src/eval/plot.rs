//! PNG plots of the AP curves: AP against the 3D IoU threshold, against the
//! rotation threshold (translation ignored) and against the translation
//! threshold (rotation ignored), one line per category and the mean, as the
//! published evaluation draws them. Drawn with plotters into a buffer, text
//! in the embedded DejaVu Sans (no system fonts needed).

use std::path::{Path, PathBuf};
use std::sync::Once;

use plotters::prelude::*;

use super::{Curves, Evaluation, Grids};

/// Picture size of each plot, pixels.
pub const PLOT_SIZE: (u32, u32) = (640, 480);

/// Line colours of the six categories; the mean is drawn thick and black.
const COLOURS: [RGBColor; 6] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
];

#[derive(Debug, thiserror::Error)]
pub enum PlotError {
    #[error("{}: {what}", path.display())]
    Draw { path: PathBuf, what: String },
    #[error(transparent)]
    Write(#[from] crate::recording::RecordingError),
    #[error("{}: {error}", path.display())]
    Io {
        path: PathBuf,
        error: std::io::Error,
    },
}

/// The three plots.
#[derive(Clone, Copy)]
enum Axis {
    Iou,
    Rotation,
    Translation,
}

/// One curve of a plot.
struct Line {
    name: String,
    ys: Vec<f64>,
    colour: RGBColor,
    width: u32,
}

impl Axis {
    const ALL: [Axis; 3] = [Axis::Iou, Axis::Rotation, Axis::Translation];

    fn file(self) -> &'static str {
        match self {
            Axis::Iou => "ap_iou.png",
            Axis::Rotation => "ap_rotation.png",
            Axis::Translation => "ap_translation.png",
        }
    }

    fn title(self) -> &'static str {
        match self {
            Axis::Iou => "AP against 3D IoU threshold",
            Axis::Rotation => "AP against rotation threshold",
            Axis::Translation => "AP against translation threshold",
        }
    }

    fn x_label(self) -> &'static str {
        match self {
            Axis::Iou => "3D IoU threshold (%)",
            Axis::Rotation => "rotation error threshold (degrees)",
            Axis::Translation => "translation error threshold (cm)",
        }
    }

    /// AP falls with the IoU threshold and rises with the error
    /// thresholds: the legend goes where the curves are not.
    fn legend(self) -> SeriesLabelPosition {
        match self {
            Axis::Iou => SeriesLabelPosition::UpperRight,
            Axis::Rotation | Axis::Translation => SeriesLabelPosition::LowerRight,
        }
    }

    /// The thresholds drawn. As published, the grids' final "ignore" entries
    /// (360°, 100 cm) are not drawn.
    fn xs(self, g: &Grids) -> Vec<f64> {
        match self {
            Axis::Iou => g.iou.iter().map(|v| 100.0 * v).collect(),
            Axis::Rotation => g.degrees[..g.degrees.len().saturating_sub(1)].to_vec(),
            Axis::Translation => g.centimetres[..g.centimetres.len().saturating_sub(1)].to_vec(),
        }
    }

    /// The curve drawn: rotation with the last (ignore-translation)
    /// translation threshold, translation with the last (ignore-rotation)
    /// rotation threshold, as published.
    fn curve(self, c: &Curves, g: &Grids) -> Option<Vec<f64>> {
        let n = g.centimetres.len();
        let last_rotation = g.degrees.len().saturating_sub(1);
        match self {
            Axis::Iou => c.iou.clone(),
            Axis::Rotation => c
                .pose
                .as_ref()
                .map(|p| (0..last_rotation).map(|i| p[i * n + n - 1]).collect()),
            Axis::Translation => c.pose.as_ref().map(|p| {
                (0..n.saturating_sub(1))
                    .map(|j| p[last_rotation * n + j])
                    .collect()
            }),
        }
    }
}

/// Writes `MODE_ap_iou.png`, `MODE_ap_rotation.png` and
/// `MODE_ap_translation.png` (MODE the IoU mode's name) into `dir`
/// (created if missing); returns their paths.
pub fn write_plots(eval: &Evaluation, dir: &Path) -> Result<Vec<PathBuf>, PlotError> {
    std::fs::create_dir_all(dir).map_err(|error| PlotError::Io {
        path: dir.to_path_buf(),
        error,
    })?;
    register_font();
    let g = &eval.grids;
    let mut written = Vec::new();
    for axis in Axis::ALL {
        let path = dir.join(format!("{}_{}", eval.mode.name(), axis.file()));
        let mut lines = Vec::new();
        for (c, colour) in eval.classes.iter().zip(COLOURS) {
            if let Some(ys) = axis.curve(&c.curves, g) {
                lines.push(Line {
                    name: c.category.name().to_string(),
                    ys,
                    colour,
                    width: 2,
                });
            }
        }
        if let Some(ys) = axis.curve(&eval.mean, g) {
            lines.push(Line {
                name: "mean".to_string(),
                ys,
                colour: BLACK,
                width: 3,
            });
        }
        let title = format!("{} ({} IoU)", axis.title(), eval.mode.name());
        let rgb =
            draw(&title, axis.x_label(), &axis.xs(g), &lines, axis.legend()).map_err(|what| {
                PlotError::Draw {
                    path: path.clone(),
                    what,
                }
            })?;
        crate::recording::write_rgb_png(&path, PLOT_SIZE.0, PLOT_SIZE.1, &rgb)?;
        written.push(path);
    }
    Ok(written)
}

fn register_font() {
    static FONT: Once = Once::new();
    FONT.call_once(|| {
        // The embedded font is valid; a failure would only lose the text.
        let _ = plotters::style::register_font(
            "sans-serif",
            FontStyle::Normal,
            dejavu::sans::regular(),
        );
    });
}

/// Draws one plot into an RGB8 buffer.
fn draw(
    title: &str,
    x_label: &str,
    xs: &[f64],
    lines: &[Line],
    legend: SeriesLabelPosition,
) -> Result<Vec<u8>, String> {
    let (w, h) = PLOT_SIZE;
    let mut rgb = vec![255u8; (w * h * 3) as usize];
    let x_max = xs.last().copied().unwrap_or(1.0).max(1e-9);
    {
        let root = BitMapBackend::with_buffer(&mut rgb, (w, h)).into_drawing_area();
        root.fill(&WHITE).map_err(|e| e.to_string())?;
        let mut chart = ChartBuilder::on(&root)
            .caption(title, ("sans-serif", 20))
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(50)
            .build_cartesian_2d(0f64..x_max, 0f64..100f64)
            .map_err(|e| e.to_string())?;
        chart
            .configure_mesh()
            .x_desc(x_label)
            .y_desc("AP (%)")
            .x_label_formatter(&|v| format!("{v}"))
            .y_label_formatter(&|v| format!("{v:.0}"))
            .draw()
            .map_err(|e| e.to_string())?;
        for line in lines {
            let style = line.colour.stroke_width(line.width);
            chart
                .draw_series(LineSeries::new(
                    xs.iter().zip(&line.ys).map(|(&x, &y)| (x, 100.0 * y)),
                    style,
                ))
                .map_err(|e| e.to_string())?
                .label(line.name.as_str())
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], style));
        }
        chart
            .configure_series_labels()
            .position(legend)
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK)
            .draw()
            .map_err(|e| e.to_string())?;
        root.present().map_err(|e| e.to_string())?;
    }
    Ok(rgb)
}
