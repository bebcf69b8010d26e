//! The replays' PNGs, one plotting module for every dataset: the font lookup, the square map
//! panel and the legend they share here; the MRCLAM figure ([`render`], `mrclam.rs`: the map
//! with 95 % ellipses and the path over the true one, the position error with the filter's 3σ)
//! and the Victoria Park one ([`victoria::render`]). The fleet figure is in `mrclam_multi.rs`.
//!
//! Text needs a TrueType font, read at run time (pure-Rust rasteriser, no system libraries):
//! `SLAMD_FONT` if set, else the first of a few common system paths. Without one the plot is
//! drawn without text.

mod mrclam;
pub mod victoria;

pub use mrclam::render;

use std::sync::OnceLock;

use plotters::prelude::*;
use plotters::style::FontStyle;

/// Drawing failed.
#[derive(Debug, thiserror::Error)]
#[error("plot: {0}")]
pub struct PlotError(String);

pub(super) fn pe(e: impl std::fmt::Display) -> PlotError {
    PlotError(e.to_string())
}

const FONT_PATHS: [&str; 5] = [
    "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/truetype/liberation/LiberationSans-Regular.ttf",
    "/usr/share/fonts/truetype/liberation2/LiberationSans-Regular.ttf",
    "/usr/share/fonts/TTF/DejaVuSans.ttf",
    "/Library/Fonts/Arial.ttf",
];

/// Registers a font as `sans-serif` once (`SLAMD_FONT`, then common system paths); true when
/// text can be drawn. Shared by every replay plot.
pub(super) fn has_font() -> bool {
    static FONT: OnceLock<bool> = OnceLock::new();
    *FONT.get_or_init(|| {
        let candidates: Vec<String> = match std::env::var("SLAMD_FONT") {
            Ok(p) => vec![p],
            Err(_) => FONT_PATHS.iter().map(|s| s.to_string()).collect(),
        };
        candidates.iter().any(|p| {
            std::fs::read(p).ok().is_some_and(|bytes| {
                let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
                plotters::style::register_font("sans-serif", FontStyle::Normal, bytes).is_ok()
            })
        })
    })
}

/// Width and height of the PNG \[px\].
pub const SIZE: (u32, u32) = (1500, 720);

/// The square map panel every replay plot draws on: centred at `centre` with half-width
/// `half` [m], captioned `title` and with axis labels (`x_desc`, label area width) when fonts
/// were found (`text`), bare otherwise.
pub(super) fn map_chart<'a, DB: DrawingBackend>(
    area: &'a DrawingArea<DB, plotters::coord::Shift>,
    title: &str,
    text: bool,
    (cx, cy): (f64, f64),
    half: f64,
    (x_desc, y_area): (&str, u32),
) -> Result<
    ChartContext<
        'a,
        DB,
        Cartesian2d<plotters::coord::types::RangedCoordf64, plotters::coord::types::RangedCoordf64>,
    >,
    PlotError,
> {
    let mut b = ChartBuilder::on(area);
    b.margin(15)
        .x_label_area_size(if text { 40 } else { 10 })
        .y_label_area_size(if text { y_area } else { 10 });
    if text {
        b.caption(title, ("sans-serif", 20));
    }
    let mut chart = b
        .build_cartesian_2d(cx - half..cx + half, cy - half..cy + half)
        .map_err(pe)?;
    let mut mesh = chart.configure_mesh();
    mesh.light_line_style(WHITE.mix(0.0));
    if text {
        mesh.x_desc(x_desc).y_desc("y [m]");
    } else {
        mesh.x_labels(0).y_labels(0);
    }
    mesh.draw().map_err(pe)?;
    Ok(chart)
}

/// The legend every replay panel draws: upper left, on a translucent white box.
pub(super) fn legend<'a, DB: DrawingBackend + 'a>(
    chart: &mut ChartContext<
        'a,
        DB,
        Cartesian2d<plotters::coord::types::RangedCoordf64, plotters::coord::types::RangedCoordf64>,
    >,
) -> Result<(), PlotError> {
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::UpperLeft)
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK.mix(0.3))
        .label_font(("sans-serif", 14))
        .draw()
        .map_err(pe)
}
