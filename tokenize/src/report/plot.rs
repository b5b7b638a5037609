//! The report's figures, drawn once per backend (SVG string, RGB bitmap
//! encoded as PNG) from the same drawing code.
//!
//! Text in bitmaps is rasterised with ab_glyph from the DejaVu Sans file
//! bundled in `assets/`, so a PNG looks the same on every machine and no
//! system font lookup happens; both backends are deterministic, so the
//! figures are byte-stable too.

use std::sync::Once;

use plotters::coord::Shift;
use plotters::prelude::*;

use super::config::Family;
use super::eval::VariantResult;
use crate::TokenizeError;

const FONT: &[u8] = include_bytes!("../../assets/DejaVuSans.ttf");
const W: u32 = 900;
const H: u32 = 600;

fn register_font() {
    static ONCE: Once = Once::new();
    ONCE.call_once(|| {
        // The bundled file is a valid TrueType font; a failure would only
        // mean bitmap text is missing, which the PNG test would catch.
        let _ = plotters::style::register_font("sans-serif", FontStyle::Normal, FONT);
    });
}

fn perr(e: impl std::fmt::Display) -> TokenizeError {
    TokenizeError::InvalidInput(format!("drawing a plot: {e}"))
}

fn color(f: Family) -> RGBColor {
    match f {
        Family::Fact => RGBColor(214, 39, 40),
        Family::VqMse => RGBColor(31, 119, 180),
        Family::Fast => RGBColor(44, 160, 44),
        Family::FastPlus => RGBColor(148, 103, 189),
        Family::Binning => RGBColor(127, 127, 127),
        Family::Pq => RGBColor(255, 127, 14),
    }
}

/// The positive range [lo, hi] of `values`, widened by a margin on a log scale.
fn log_range(values: impl Iterator<Item = f64>) -> (f64, f64) {
    let (mut lo, mut hi) = (f64::INFINITY, 0f64);
    for v in values.filter(|v| v.is_finite() && *v > 0.0) {
        lo = lo.min(v);
        hi = hi.max(v);
    }
    if !lo.is_finite() {
        return (0.1, 10.0);
    }
    if hi <= lo {
        hi = lo * 10.0;
    }
    (lo / 1.5, hi * 1.5)
}

fn draw_mse_vs_tokens<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    results: &[VariantResult],
) -> Result<(), TokenizeError>
where
    DB::ErrorType: 'static,
{
    root.fill(&WHITE).map_err(perr)?;
    let pts: Vec<(Family, f64, f64)> = results
        .iter()
        .map(|r| (r.family, r.tokens_per_chunk.mean, r.error.mse_norm_mean))
        .filter(|(_, x, y)| *x > 0.0 && *y > 0.0 && x.is_finite() && y.is_finite())
        .collect();
    let (x0, x1) = log_range(pts.iter().map(|p| p.1));
    let (y0, y1) = log_range(pts.iter().map(|p| p.2));
    let mut chart = ChartBuilder::on(root)
        .caption(
            "Reconstruction MSE vs tokens per chunk (validation)",
            ("sans-serif", 22),
        )
        .margin(15)
        .x_label_area_size(45)
        .y_label_area_size(70)
        .build_cartesian_2d((x0..x1).log_scale(), (y0..y1).log_scale())
        .map_err(perr)?;
    chart
        .configure_mesh()
        .x_desc("tokens per chunk (mean)")
        .y_desc("MSE (normalized units)")
        .label_style(("sans-serif", 14))
        .axis_desc_style(("sans-serif", 16))
        .draw()
        .map_err(perr)?;
    for fam in [
        Family::Fact,
        Family::VqMse,
        Family::Fast,
        Family::FastPlus,
        Family::Binning,
        Family::Pq,
    ] {
        let mut line: Vec<(f64, f64)> = pts
            .iter()
            .filter(|p| p.0 == fam)
            .map(|p| (p.1, p.2))
            .collect();
        if line.is_empty() {
            continue;
        }
        line.sort_by(|a, b| a.0.total_cmp(&b.0));
        let c = color(fam);
        chart
            .draw_series(LineSeries::new(line.clone(), c.stroke_width(2)))
            .map_err(perr)?
            .label(fam.label())
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], c.stroke_width(2)));
        chart
            .draw_series(line.iter().map(|&p| Circle::new(p, 4, c.filled())))
            .map_err(perr)?;
    }
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .label_font(("sans-serif", 14))
        .position(SeriesLabelPosition::UpperRight)
        .draw()
        .map_err(perr)?;
    root.present().map_err(perr)?;
    Ok(())
}

fn draw_per_dim<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    results: &[&VariantResult],
) -> Result<(), TokenizeError>
where
    DB::ErrorType: 'static,
{
    root.fill(&WHITE).map_err(perr)?;
    // Dimensions in the order of the first variant (embodiment, slot).
    let dims: Vec<(String, usize)> = results
        .first()
        .map(|r| {
            r.per_dim
                .iter()
                .map(|d| (d.embodiment.clone(), d.index))
                .collect()
        })
        .unwrap_or_default();
    let (y0, y1) = log_range(
        results
            .iter()
            .flat_map(|r| r.per_dim.iter().map(|d| d.mse_norm)),
    );
    let n = dims.len().max(1);
    let mut chart = ChartBuilder::on(root)
        .caption(
            "Per-dimension MSE (normalized units, validation)",
            ("sans-serif", 22),
        )
        .margin(15)
        .x_label_area_size(45)
        .y_label_area_size(70)
        .build_cartesian_2d(0f64..n as f64, (y0..y1).log_scale())
        .map_err(perr)?;
    chart
        .configure_mesh()
        .disable_x_mesh()
        .x_desc("action dimension (slot index within the embodiment)")
        .y_desc("MSE (normalized units)")
        .x_labels(n.min(30))
        .x_label_formatter(&|x| {
            let i = x.floor() as usize;
            dims.get(i).map(|d| d.1.to_string()).unwrap_or_default()
        })
        .label_style(("sans-serif", 12))
        .axis_desc_style(("sans-serif", 16))
        .draw()
        .map_err(perr)?;
    let k = results.len().max(1) as f64;
    for (vi, r) in results.iter().enumerate() {
        let c = color(r.family);
        let bars: Vec<Rectangle<(f64, f64)>> = r
            .per_dim
            .iter()
            .filter_map(|d| {
                let i = dims
                    .iter()
                    .position(|x| x.0 == d.embodiment && x.1 == d.index)?;
                let w = 0.8 / k;
                let left = i as f64 + 0.1 + vi as f64 * w;
                let v = d.mse_norm.max(y0);
                Some(Rectangle::new([(left, y0), (left + w, v)], c.filled()))
            })
            .collect();
        chart
            .draw_series(bars)
            .map_err(perr)?
            .label(format!("{} ({})", r.family.label(), r.name))
            .legend(move |(x, y)| Rectangle::new([(x, y - 5), (x + 15, y + 5)], c.filled()));
    }
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .label_font(("sans-serif", 14))
        .position(SeriesLabelPosition::UpperRight)
        .draw()
        .map_err(perr)?;
    root.present().map_err(perr)?;
    Ok(())
}

/// Which figure to draw.
pub enum Figure<'a> {
    MseVsTokens(&'a [VariantResult]),
    PerDim(&'a [&'a VariantResult]),
}

fn draw<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    fig: &Figure,
) -> Result<(), TokenizeError>
where
    DB::ErrorType: 'static,
{
    match fig {
        Figure::MseVsTokens(r) => draw_mse_vs_tokens(root, r),
        Figure::PerDim(r) => draw_per_dim(root, r),
    }
}

/// The figure as an SVG document.
pub fn svg(fig: &Figure) -> Result<String, TokenizeError> {
    // Text extents are measured with the font even for SVG output.
    register_font();
    let mut s = String::new();
    {
        let root = SVGBackend::with_string(&mut s, (W, H)).into_drawing_area();
        draw(&root, fig)?;
    }
    Ok(s)
}

/// The figure as PNG bytes (8-bit RGB).
pub fn png(fig: &Figure) -> Result<Vec<u8>, TokenizeError> {
    register_font();
    let mut buf = vec![0u8; (W * H * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut buf, (W, H)).into_drawing_area();
        draw(&root, fig)?;
    }
    let mut out = Vec::new();
    {
        let mut enc = png::Encoder::new(&mut out, W, H);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        let mut w = enc.write_header().map_err(perr)?;
        w.write_image_data(&buf).map_err(perr)?;
        w.finish().map_err(perr)?;
    }
    Ok(out)
}
