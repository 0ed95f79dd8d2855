//! Line figures for the Python side's studies (PNG or SVG), in the command line's style:
//! the repository's own font, one colour per series, an optional band per series.

use plotters::prelude::*;
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList};

static FONT: &[u8] = include_bytes!("../../../assets/DejaVuSans.ttf");

const COLOURS: [RGBColor; 8] = [
    RGBColor(0, 0, 0),
    RGBColor(31, 119, 180),
    RGBColor(214, 39, 40),
    RGBColor(44, 160, 44),
    RGBColor(148, 103, 189),
    RGBColor(255, 127, 14),
    RGBColor(140, 86, 75),
    RGBColor(23, 190, 207),
];

struct Series {
    name: String,
    x: Vec<f64>,
    y: Vec<f64>,
    band: Option<(Vec<f64>, Vec<f64>)>,
}

fn draw<DB: DrawingBackend>(
    root: DrawingArea<DB, plotters::coord::Shift>,
    title: &str,
    x_label: &str,
    y_label: &str,
    series: &[Series],
) -> Result<(), String>
where
    DB::ErrorType: 'static,
{
    let err = |e: &dyn std::fmt::Debug| format!("{e:?}");
    let xs = series.iter().flat_map(|s| s.x.iter().copied());
    let ys = series.iter().flat_map(|s| {
        s.y.iter()
            .chain(s.band.iter().flat_map(|(lo, hi)| lo.iter().chain(hi)))
            .copied()
    });
    let (x0, x1) = xs.fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| {
        (a.min(v), b.max(v))
    });
    let (y0, y1) = ys
        .filter(|v| v.is_finite())
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| {
            (a.min(v), b.max(v))
        });
    if !(x0.is_finite() && y0.is_finite()) {
        return Err("nothing to plot".into());
    }
    let pad = |a: f64, b: f64| {
        let w = (b - a).abs().max(1e-12 * a.abs().max(1.0));
        (a - 0.05 * w, b + 0.05 * w)
    };
    let (x0, x1) = pad(x0, x1);
    let (y0, y1) = pad(y0, y1);
    root.fill(&WHITE).map_err(|e| err(&e))?;
    let mut chart = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 22))
        .margin(16)
        .x_label_area_size(48)
        .y_label_area_size(80)
        .build_cartesian_2d(x0..x1, y0..y1)
        .map_err(|e| err(&e))?;
    chart
        .configure_mesh()
        .x_desc(x_label)
        .y_desc(y_label)
        .label_style(("sans-serif", 15))
        .draw()
        .map_err(|e| err(&e))?;
    for (k, s) in series.iter().enumerate() {
        let c = COLOURS[k % COLOURS.len()];
        if let Some((lo, hi)) = &s.band {
            let mut poly: Vec<(f64, f64)> = s.x.iter().copied().zip(hi.iter().copied()).collect();
            poly.extend(s.x.iter().copied().zip(lo.iter().copied()).rev());
            chart
                .draw_series(std::iter::once(Polygon::new(poly, c.mix(0.15).filled())))
                .map_err(|e| err(&e))?;
        }
        let pts: Vec<(f64, f64)> = s.x.iter().copied().zip(s.y.iter().copied()).collect();
        chart
            .draw_series(LineSeries::new(pts.clone(), c.stroke_width(2)))
            .map_err(|e| err(&e))?
            .label(s.name.clone())
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], c.stroke_width(2)));
        chart
            .draw_series(pts.into_iter().map(|p| Circle::new(p, 3, c.filled())))
            .map_err(|e| err(&e))?;
    }
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .label_font(("sans-serif", 14))
        .draw()
        .map_err(|e| err(&e))?;
    root.present().map_err(|e| err(&e))
}

/// Draws line series to `path` (`.png` or `.svg`): `series` is a list of dicts with `name`,
/// `x`, `y` and optionally `lo`, `hi` (a shaded band).
#[pyfunction]
pub fn plot_lines(
    path: &str,
    title: &str,
    x_label: &str,
    y_label: &str,
    series: &Bound<'_, PyList>,
) -> PyResult<()> {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        let _ = plotters::style::register_font("sans-serif", FontStyle::Normal, FONT);
    });
    let mut all = Vec::new();
    for item in series.iter() {
        let d = item.cast::<PyDict>()?;
        let get = |k: &str| -> PyResult<Option<Vec<f64>>> {
            d.get_item(k)?.map(|v| v.extract::<Vec<f64>>()).transpose()
        };
        let name: String = d
            .get_item("name")?
            .map(|v| v.extract())
            .transpose()?
            .unwrap_or_default();
        let x = get("x")?.unwrap_or_default();
        let y = get("y")?.unwrap_or_default();
        let band = match (get("lo")?, get("hi")?) {
            (Some(lo), Some(hi)) => Some((lo, hi)),
            _ => None,
        };
        all.push(Series { name, x, y, band });
    }
    let out = std::path::Path::new(path);
    let result = match out.extension().and_then(|e| e.to_str()) {
        Some("png") => draw(
            BitMapBackend::new(out, (960, 600)).into_drawing_area(),
            title,
            x_label,
            y_label,
            &all,
        ),
        Some("svg") => draw(
            SVGBackend::new(out, (960, 600)).into_drawing_area(),
            title,
            x_label,
            y_label,
            &all,
        ),
        _ => Err(format!("{path}: use .png or .svg")),
    };
    result.map_err(|e| crate::SolverError::new_err(format!("drawing {path}: {e}")))
}
