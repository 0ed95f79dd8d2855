//! Figures of solver logs: exact gradient-mapping norms against samples, log scale.

use std::path::Path;

use anyhow::{bail, Context, Result};
use plotters::coord::types::RangedCoordf64;
use plotters::prelude::*;
use rrl::solve::IterRecord;

static FONT: &[u8] = include_bytes!("../../../assets/DejaVuSans.ttf");

pub(crate) fn register_font() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        let _ = plotters::style::register_font("sans-serif", FontStyle::Normal, FONT);
    });
}

/// Draws `records` to `path` (`.png` or `.svg`): ‖G_θ‖, ‖G_ξ‖ and their total against sampled
/// transitions (or iterations when nothing was sampled), with the phase switch marked.
pub fn plot_records(records: &[IterRecord], title: &str, path: &Path) -> Result<()> {
    register_font();
    if records.is_empty() {
        bail!("nothing to plot: the log has no records");
    }
    on_backend!(path, |root| draw(root, records, title))
}

/// Runs `$draw` on a 960×600 drawing area of the PNG or SVG backend that `$path`'s extension
/// names (a macro: the two backends are different types).
macro_rules! on_backend {
    ($path:expr, |$root:ident| $draw:expr) => {{
        let path: &::std::path::Path = $path;
        let ext = path
            .extension()
            .and_then(|e| e.to_str())
            .unwrap_or("")
            .to_ascii_lowercase();
        match ext.as_str() {
            "png" => {
                // Drawn into a buffer, then encoded with a fixed filter and fast compression
                // (plotters' own writer tries every filter on every row: most of the time).
                let (w, h) = (960u32, 600u32);
                let mut pixels = vec![0u8; 3 * w as usize * h as usize];
                {
                    let $root =
                        ::plotters::prelude::BitMapBackend::with_buffer(&mut pixels, (w, h))
                            .into_drawing_area();
                    $draw?;
                }
                $crate::plot::write_png(path, &pixels, w, h)
            }
            "svg" => {
                let $root =
                    ::plotters::prelude::SVGBackend::new(path, (960, 600)).into_drawing_area();
                $draw
            }
            other => ::anyhow::bail!(
                "{}: unknown figure format {other:?}; use .png or .svg",
                path.display()
            ),
        }
    }};
}
pub(crate) use on_backend;

/// Writes 8-bit RGB `pixels` (`w × h`, row by row) to `path` as a PNG: the `Paeth` filter on
/// every row and fast compression. Choosing a filter per row, as plotters' own writer does,
/// costs about twice the time for a file about 8% smaller.
pub(crate) fn write_png(path: &Path, pixels: &[u8], w: u32, h: u32) -> Result<()> {
    let file =
        std::fs::File::create(path).with_context(|| format!("creating {}", path.display()))?;
    let mut encoder = png::Encoder::new(std::io::BufWriter::new(file), w, h);
    encoder.set_color(png::ColorType::Rgb);
    encoder.set_depth(png::BitDepth::Eight);
    encoder.set_compression(png::Compression::Fast);
    encoder.set_filter(png::FilterType::Paeth);
    encoder.set_adaptive_filter(png::AdaptiveFilterType::NonAdaptive);
    let mut writer = encoder
        .write_header()
        .with_context(|| format!("writing {}", path.display()))?;
    writer
        .write_image_data(pixels)
        .and_then(|()| writer.finish())
        .with_context(|| format!("writing {}", path.display()))
}

fn draw<DB: DrawingBackend>(
    root: DrawingArea<DB, plotters::coord::Shift>,
    records: &[IterRecord],
    title: &str,
) -> Result<()>
where
    DB::ErrorType: 'static,
{
    let by_samples = records.iter().any(|r| r.samples > 0);
    // x: cumulative samples, or the global iteration count in exact mode.
    let xs: Vec<f64> = records
        .iter()
        .enumerate()
        .map(|(i, r)| {
            if by_samples {
                r.samples as f64
            } else {
                i as f64
            }
        })
        .collect();
    let total: Vec<f64> = records
        .iter()
        .map(|r| r.grad_map_theta.hypot(r.grad_map_xi))
        .collect();
    let series: [(&str, Vec<f64>, RGBColor); 3] = [
        ("total √(‖G_θ‖² + ‖G_ξ‖²)", total, BLACK),
        (
            "‖G_θ‖",
            records.iter().map(|r| r.grad_map_theta).collect(),
            RGBColor(31, 119, 180),
        ),
        (
            "‖G_ξ‖",
            records.iter().map(|r| r.grad_map_xi).collect(),
            RGBColor(214, 39, 40),
        ),
    ];
    let (lo, hi) = log_range(series.iter().flat_map(|s| s.1.iter().copied()))?;
    let xmax = xs.last().copied().unwrap_or(1.0).max(1.0);
    let x_desc = if by_samples {
        "sampled transitions"
    } else {
        "outer iteration"
    };
    let x_label = |x: &f64| {
        if by_samples {
            format!("{:.0}M", x / 1e6)
        } else {
            format!("{x:.0}")
        }
    };
    let mut chart = log_chart(
        &root,
        title,
        xmax,
        (lo, hi),
        (x_desc, "exact gradient-mapping norm"),
        &x_label,
    )?;
    // The total last, so that it stays visible where it meets a component.
    for (name, ys, color) in series.iter().rev() {
        let pts: Vec<(f64, f64)> = xs
            .iter()
            .zip(ys)
            .filter(|(_, y)| **y > 0.0)
            .map(|(x, y)| (*x, *y))
            .collect();
        let c = *color;
        chart
            .draw_series(LineSeries::new(pts, c.stroke_width(2)))
            .map_err(|e| anyhow::anyhow!("{e:?}"))?
            .label(*name)
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], c.stroke_width(2)));
    }
    if let Some(i) = records.iter().position(|r| r.phase == 2) {
        let x = xs[i.saturating_sub(1)];
        let style = RGBColor(255, 127, 14).stroke_width(3);
        chart
            .draw_series(std::iter::once(PathElement::new(
                vec![(x, lo / 1.5), (x, hi * 1.5)],
                style,
            )))
            .map_err(|e| anyhow::anyhow!("{e:?}"))?
            .label("Phase I → Phase II")
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], style));
    }
    finish_chart(&mut chart, &root)
}

/// Draws the runs of `rrl reproduce --compare` to `path` (`.png` or `.svg`): each run's total
/// gradient-mapping norm against sampled transitions, log scale, one colour each. Runs that
/// sample nothing (exact gradients) are drawn dashed at the transitions the first sampled run
/// had used by the same record, as a reference.
pub fn plot_compare(runs: &[(&str, &[IterRecord])], title: &str, path: &Path) -> Result<()> {
    register_font();
    on_backend!(path, |root| draw_compare(root, runs, title))
}

/// The line colours of the figures, in order.
pub(crate) const PALETTE: [RGBColor; 6] = [
    RGBColor(31, 119, 180),
    RGBColor(214, 39, 40),
    RGBColor(44, 160, 44),
    RGBColor(148, 103, 189),
    RGBColor(255, 127, 14),
    RGBColor(140, 86, 75),
];

fn draw_compare<DB: DrawingBackend>(
    root: DrawingArea<DB, plotters::coord::Shift>,
    runs: &[(&str, &[IterRecord])],
    title: &str,
) -> Result<()>
where
    DB::ErrorType: 'static,
{
    let err = |e: &dyn std::fmt::Debug| anyhow::anyhow!("{e:?}");
    // The x of each record: its samples, or for runs that sample nothing those of the first
    // sampled run at the same record.
    let reference: Option<&[IterRecord]> = runs
        .iter()
        .find(|(_, r)| r.iter().any(|x| x.samples > 0))
        .map(|(_, r)| *r);
    // (name, sampled, points) of each run.
    type Curve<'n> = (&'n str, bool, Vec<(f64, f64)>);
    let curves: Vec<Curve> = runs
        .iter()
        .map(|(name, records)| {
            let sampled = records.iter().any(|r| r.samples > 0);
            let pts = records
                .iter()
                .enumerate()
                .map(|(i, r)| {
                    let x = if sampled {
                        r.samples as f64
                    } else {
                        reference
                            .and_then(|f| f.get(i))
                            .map_or(i as f64, |f| f.samples as f64)
                    };
                    (x, r.grad_map_total())
                })
                .filter(|(_, y)| *y > 0.0 && y.is_finite())
                .collect();
            (*name, sampled, pts)
        })
        .collect();
    let (lo, hi) = log_range(curves.iter().flat_map(|c| c.2.iter().map(|p| p.1)))?;
    let xmax = curves
        .iter()
        .flat_map(|c| c.2.iter().map(|p| p.0))
        .fold(1.0f64, f64::max);
    let mut chart = log_chart(
        &root,
        title,
        xmax,
        (lo, hi),
        (
            "sampled transitions",
            "exact gradient-mapping norm ‖(G_θ, G_ξ)‖",
        ),
        &|x| format!("{:.1}M", x / 1e6),
    )?;
    let mut colors = PALETTE.iter().cycle();
    for (name, sampled, pts) in curves {
        if sampled {
            let c = *colors.next().expect("a cycle");
            chart
                .draw_series(LineSeries::new(pts, c.stroke_width(2)))
                .map_err(|e| err(&e))?
                .label(name)
                .legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 20, y)], c.stroke_width(2))
                });
        } else {
            let style = BLACK.stroke_width(2);
            chart
                .draw_series(DashedLineSeries::new(pts, 8, 5, style))
                .map_err(|e| err(&e))?
                .label(format!("{name} (reference, same iterations)"))
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], style));
        }
    }
    finish_chart(&mut chart, &root)
}

/// The smallest and largest positive finite value of `values` (a log axis's range).
fn log_range(values: impl Iterator<Item = f64>) -> Result<(f64, f64)> {
    let (lo, hi) = values
        .filter(|v| *v > 0.0 && v.is_finite())
        .fold((f64::INFINITY, 0.0f64), |(lo, hi), v| {
            (lo.min(v), hi.max(v))
        });
    if !lo.is_finite() {
        bail!("nothing to plot: every gradient-mapping norm is zero or not finite");
    }
    Ok((lo, hi))
}

/// A chart titled `title` on a white `root`: x linear on `[0, xmax]`, y logarithmic around
/// `[lo, hi]`, with its mesh drawn.
fn log_chart<'a, DB: DrawingBackend>(
    root: &'a DrawingArea<DB, plotters::coord::Shift>,
    title: &str,
    xmax: f64,
    (lo, hi): (f64, f64),
    (x_desc, y_desc): (&str, &str),
    x_label: &dyn Fn(&f64) -> String,
) -> Result<ChartContext<'a, DB, Cartesian2d<RangedCoordf64, LogCoord<f64>>>>
where
    DB::ErrorType: 'static,
{
    let err = |e: &dyn std::fmt::Debug| anyhow::anyhow!("{e:?}");
    root.fill(&WHITE).map_err(|e| err(&e))?;
    let mut chart = ChartBuilder::on(root)
        .caption(title, ("sans-serif", 22))
        .margin(16)
        .x_label_area_size(48)
        .y_label_area_size(72)
        .build_cartesian_2d(0.0..xmax, (lo / 1.5..hi * 1.5).log_scale())
        .map_err(|e| err(&e))?;
    chart
        .configure_mesh()
        .x_desc(x_desc)
        .y_desc(y_desc)
        .label_style(("sans-serif", 15))
        .x_label_formatter(x_label)
        .draw()
        .map_err(|e| err(&e))?;
    Ok(chart)
}

/// Draws `chart`'s legend and writes `root` out.
fn finish_chart<'a, DB: DrawingBackend + 'a>(
    chart: &mut ChartContext<'a, DB, Cartesian2d<RangedCoordf64, LogCoord<f64>>>,
    root: &DrawingArea<DB, plotters::coord::Shift>,
) -> Result<()>
where
    DB::ErrorType: 'static,
{
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .label_font(("sans-serif", 15))
        .draw()
        .map_err(|e| anyhow::anyhow!("{e:?}"))?;
    root.present()
        .map_err(|e| anyhow::anyhow!("{e:?}"))
        .context("writing the figure")?;
    Ok(())
}

/// Reads a JSONL log of records.
pub fn read_log(path: &Path) -> Result<Vec<IterRecord>> {
    let text = crate::output::read_input(path)?;
    text.lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .map(|(i, l)| {
            serde_json::from_str(l)
                .with_context(|| format!("{}: line {}: not a solver record", path.display(), i + 1))
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pixels(path: &Path) -> Vec<u8> {
        let decoder = png::Decoder::new(std::fs::File::open(path).unwrap());
        let mut reader = decoder.read_info().unwrap();
        let mut buf = vec![0; reader.output_buffer_size()];
        let info = reader.next_frame(&mut buf).unwrap();
        assert_eq!((info.width, info.height), (960, 600));
        buf.truncate(info.buffer_size());
        buf
    }

    /// The figure's PNG holds the pixels plotters' own PNG writer gives for the same drawing.
    #[test]
    fn the_png_writer_keeps_plotters_pixels() {
        let records: Vec<IterRecord> = (0..60)
            .map(|i| IterRecord {
                phase: if i < 30 { 1 } else { 2 },
                iteration: i,
                objective: -4.0 - 0.01 * i as f64,
                grad_map_theta: 0.5 / (1.0 + i as f64),
                grad_map_xi: 0.2 * (1.0 + (i as f64).sin().abs()),
                residual: None,
                samples: 1000 * i as u64,
                seconds: 0.0,
            })
            .collect();
        let dir = tempfile::tempdir().unwrap();
        let (ours, own) = (dir.path().join("ours.png"), dir.path().join("own.png"));
        plot_records(&records, "a title", &ours).unwrap();
        draw(
            BitMapBackend::new(&own, (960, 600)).into_drawing_area(),
            &records,
            "a title",
        )
        .unwrap();
        let (a, b) = (pixels(&ours), pixels(&own));
        assert_eq!(a.len(), 960 * 600 * 3);
        assert!(a == b, "the pixels differ");
        // Not a blank image: the curves and the text are drawn.
        assert!(a.iter().filter(|&&v| v < 128).count() > 1000);
    }
}
