//! `cbem._native`: the runner's library as a Python extension (pyo3, abi3). The Python package
//! `cbem` wraps it; docs/DESIGN.md §10 describes the binding.
//!
//! Everything numeric happens in `cbem-runner`: an array is converted to the same raw raster a
//! file decodes to, so `Model.match` returns the numbers `cbem-run infer` writes for the same
//! pixels. The GIL is released while a model runs.

use cbem_core::contract::NODATA_TEXT;
use cbem_core::io::tiff::{tiff_tile, SampleType, Source, TileWriter};
use cbem_core::mask::Mask;
use cbem_core::plane::Plane;
use cbem_core::raster::Raster;
use cbem_runner::error::{Error, Naming, OutputKind, Param, RangeError};
use cbem_runner::infer::{Job, Matcher, SceneFacts, Settings, Views};
use cbem_runner::ort::ViewStats;
use cbem_runner::post::{ScaleChoice, UpscaledPass, WeightedMedian};
use numpy::ndarray::Array2;
use numpy::{IntoPyArray, PyArray2, PyReadonlyArrayDyn, PyUntypedArrayMethods};
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyType};
use std::path::{Path, PathBuf};
use std::sync::Mutex;

/// A (disparity, score) pair of float32 H x W arrays.
type Pair<'py> = (Bound<'py, PyArray2<f32>>, Bound<'py, PyArray2<f32>>);

/// Python's names for what the runner's messages refer to: the keyword arguments.
struct Keywords;

impl Naming for Keywords {
    fn param(&self, p: Param) -> &'static str {
        match p {
            Param::Tile => "tile",
            Param::FilterRadius => "wmf_radius",
            Param::FilterSigma => "wmf_sigma",
            Param::LrSupport => "lr_fill",
            Param::Threads => "threads",
            Param::Scales => "scales",
        }
    }

    fn output(&self, o: OutputKind) -> &'static str {
        match o {
            OutputKind::Disparity => "out",
            OutputKind::Score => "score",
            OutputKind::RightDisparity => "right_out",
            OutputKind::LrMask => "lr_mask",
            OutputKind::Preview => "preview",
            OutputKind::Report => "report",
        }
    }

    fn explicit_library(&self) -> &'static str {
        "the onnxruntime library"
    }

    fn ort_hint(&self) -> &'static str {
        "pip install onnxruntime==1.31.1 (its bundled libonnxruntime is the one cbem loads)"
    }

    fn range_hint(&self, e: &RangeError) -> Option<&'static str> {
        match e {
            RangeError::Empty { .. } => Some("min_disp must be below max_disp"),
            RangeError::TooWide { .. } => Some("narrow min_disp/max_disp"),
            _ => None,
        }
    }

    fn model_choice(&self) -> &'static str {
        "no model path given"
    }
}

/// Whether an error is about the file system (raised as `cbem.FileError`, an `OSError`) rather
/// than about the input or settings (`cbem.InputError`, a `ValueError`).
fn is_file_error(e: &Error) -> bool {
    use cbem_core::Error as C;
    match e {
        Error::Data(C::Io { .. } | C::ManifestMissing { .. }) => true,
        Error::OrtNotFound { .. } | Error::OrtMissing { .. } | Error::NoDefaultModel { .. } => true,
        // a model folder that is not there at all (a broken one is an input error)
        Error::Model { dir, .. } => !dir.is_dir(),
        Error::Output { problem, .. } => {
            matches!(problem, cbem_runner::error::OutputProblem::MissingFolder(_))
        }
        _ => false,
    }
}

/// An exception of the package's own classes (`cbem._errors`) with `msg`.
fn raise(py: Python<'_>, class: &str, msg: String) -> PyErr {
    match py
        .import("cbem._errors")
        .and_then(|m| m.getattr(class))
        .and_then(|c| c.cast_into::<PyType>().map_err(PyErr::from))
    {
        Ok(cls) => PyErr::from_type(cls, msg),
        Err(import) => import,
    }
}

/// The runner's error as the Python exception the package documents, with the runner's one line.
fn py_err(py: Python<'_>, e: Error) -> PyErr {
    let class = if is_file_error(&e) {
        "FileError"
    } else {
        "InputError"
    };
    raise(py, class, e.one_line_with(&Keywords))
}

/// An argument error raised before the runner is called.
fn input_err(py: Python<'_>, msg: String) -> PyErr {
    raise(py, "InputError", msg)
}

/// A numpy array as the raw raster a file of that sample type decodes to: H x W or H x W x C
/// (C = 1, 3 or 4), uint8 / uint16 (8- and 16-bit full scales) or float32 (already in [0, 1]).
fn raster_of(py: Python<'_>, what: &str, a: &Bound<'_, PyAny>) -> PyResult<Raster> {
    fn take<T: numpy::Element + Copy>(
        a: &Bound<'_, PyAny>,
        conv: impl Fn(T) -> f32,
    ) -> Option<(Vec<usize>, Vec<f32>)> {
        let arr: PyReadonlyArrayDyn<'_, T> = a.extract().ok()?;
        let shape = arr.shape().to_vec();
        // logical (C) order whatever the strides
        let data = arr.as_array().iter().map(|&v| conv(v)).collect();
        Some((shape, data))
    }
    let (bits, got) = if let Some(g) = take::<u8>(a, f32::from) {
        (8u8, g)
    } else if let Some(g) = take::<u16>(a, f32::from) {
        (16, g)
    } else if let Some(g) = take::<f32>(a, |v| v) {
        (32, g)
    } else {
        let dtype = a
            .getattr("dtype")
            .map(|d| d.to_string())
            .unwrap_or_else(|_| a.get_type().to_string());
        return Err(input_err(
            py,
            format!("{what}: a numpy array of uint8, uint16 or float32 is needed, got {dtype}"),
        ));
    };
    let (shape, data) = got;
    let (h, w, bands) = match shape[..] {
        [h, w] => (h, w, 1),
        [h, w, c] if matches!(c, 1 | 3 | 4) => (h, w, c),
        _ => {
            return Err(input_err(
                py,
                format!("{what}: shape {shape:?}; expected H x W or H x W x C with C = 1, 3 or 4"),
            ))
        }
    };
    Ok(Raster {
        width: w,
        height: h,
        bands,
        bit_depth: bits,
        data,
        geo: None,
    })
}

/// The options both `match` and `match_files` take, as the runner's settings.
#[allow(clippy::too_many_arguments)] // the documented keyword arguments, one each
fn settings(
    py: Python<'_>,
    min_disp: Option<f32>,
    max_disp: Option<f32>,
    scales: Option<&Bound<'_, PyAny>>,
    wmf_radius: Option<usize>,
    tile: Option<usize>,
    margin: Option<usize>,
    lr_fill: bool,
    upscaled_pass: Option<&str>,
) -> PyResult<Settings> {
    let mut s = Settings {
        range: (min_disp, max_disp),
        ..Settings::default()
    };
    if let Some(t) = tile {
        s.tile = t;
    }
    if let Some(m) = margin {
        s.margin = m;
    }
    let mut post = WeightedMedian::DEFAULT;
    if let Some(r) = wmf_radius {
        post.radius = r;
    }
    post.lr_support = lr_fill;
    s.post = post.validate().map_err(|e| py_err(py, e))?;
    if let Some(u) = upscaled_pass {
        s.upscaled = u
            .parse::<UpscaledPass>()
            .map_err(|m| input_err(py, format!("upscaled_pass: {m}")))?;
    }
    if let Some(sc) = scales {
        // numbers print as the scale grammar reads them (2.0 as "2", 1.5 as "1.5")
        let text = if let Ok(v) = sc.extract::<String>() {
            v
        } else if let Ok(v) = sc.extract::<Vec<f64>>() {
            v.iter()
                .map(|f| f.to_string())
                .collect::<Vec<_>>()
                .join(",")
        } else {
            sc.extract::<f64>()?.to_string()
        };
        s.scales = text
            .parse::<ScaleChoice>()
            .map_err(|m| input_err(py, format!("scales: {m}")))?;
    }
    Ok(s)
}

/// A loaded model (`cbem.Model` wraps it).
#[pyclass(module = "cbem._native", name = "NativeModel")]
struct NativeModel {
    inner: Mutex<Matcher>,
    path: PathBuf,
    threads: usize,
}

#[pymethods]
impl NativeModel {
    /// Loads the model folder `path` with the onnxruntime library at `ort_lib` on `threads`.
    #[new]
    fn new(py: Python<'_>, path: PathBuf, ort_lib: PathBuf, threads: usize) -> PyResult<Self> {
        if threads == 0 {
            return Err(input_err(py, "threads must be at least 1".into()));
        }
        let m = py
            .detach(|| Matcher::load(&path, Some(&ort_lib), threads))
            .map_err(|e| py_err(py, e))?;
        Ok(NativeModel {
            inner: Mutex::new(m),
            path,
            threads,
        })
    }

    /// The model folder.
    #[getter]
    fn path(&self) -> PathBuf {
        self.path.clone()
    }

    /// onnxruntime intra-op threads.
    #[getter]
    fn threads(&self) -> usize {
        self.threads
    }

    /// The model's native search range [min, max).
    #[getter]
    fn disparity_range(&self) -> (f32, f32) {
        let m = self.inner.lock().unwrap_or_else(|p| p.into_inner());
        let r = m.engine().manifest().disparity_range;
        (r.min, r.max)
    }

    /// Whether the model has a CBEM graph (the score is then its error probability).
    #[getter]
    fn has_cbem(&self) -> bool {
        let m = self.inner.lock().unwrap_or_else(|p| p.into_inner());
        m.engine().has_cbem()
    }

    /// The onnxruntime library file in use.
    #[getter]
    fn ort_library(&self) -> PathBuf {
        let m = self.inner.lock().unwrap_or_else(|p| p.into_inner());
        m.library().path.clone()
    }

    /// Disparity and score of two arrays; see `cbem.Model.match`.
    #[pyo3(signature = (left, right, min_disp=None, max_disp=None, scales=None, wmf_radius=None, nodata=None, tile=None, margin=None, lr_fill=false, upscaled_pass=None))]
    #[allow(clippy::too_many_arguments)] // the documented keyword arguments, one each
    fn match_arrays<'py>(
        &self,
        py: Python<'py>,
        left: &Bound<'py, PyAny>,
        right: &Bound<'py, PyAny>,
        min_disp: Option<f32>,
        max_disp: Option<f32>,
        scales: Option<&Bound<'py, PyAny>>,
        wmf_radius: Option<usize>,
        nodata: Option<f32>,
        tile: Option<usize>,
        margin: Option<usize>,
        lr_fill: bool,
        upscaled_pass: Option<&str>,
    ) -> PyResult<Pair<'py>> {
        let s = settings(
            py,
            min_disp,
            max_disp,
            scales,
            wmf_radius,
            tile,
            margin,
            lr_fill,
            upscaled_pass,
        )?;
        let l = raster_of(py, "left", left)?;
        let r = raster_of(py, "right", right)?;
        let mask = |r: &Raster| Mask {
            nodata,
            alpha: (r.bands == 4).then_some(3),
        };
        let (ml, mr) = (mask(&l), mask(&r));
        let run = || -> cbem_runner::Result<_> {
            let views = Views::new(
                Source::from_raster(Path::new("left array"), l, ml)?,
                Source::from_raster(Path::new("right array"), r, mr)?,
            )?;
            let mut m = self.inner.lock().unwrap_or_else(|p| p.into_inner());
            m.match_views(views, &s)
        };
        let out = py.detach(run).map_err(|e| py_err(py, e))?;
        warn_all(py, &out.report.warnings)?;
        Ok((to_array(py, out.disp)?, to_array(py, out.score)?))
    }

    /// One tile of a scene whose facts were scanned before (see `scan_scene`); see
    /// `cbem.dask.match_scene`.
    #[pyo3(signature = (left, right, facts, cols, rows, tile, min_disp=None, max_disp=None, scales=None, wmf_radius=None, margin=None, lr_fill=false, upscaled_pass=None))]
    #[allow(clippy::too_many_arguments)] // the documented keyword arguments, one each
    fn match_tile<'py>(
        &self,
        py: Python<'py>,
        left: PathBuf,
        right: PathBuf,
        facts: Facts,
        cols: (usize, usize),
        rows: (usize, usize),
        tile: usize,
        min_disp: Option<f32>,
        max_disp: Option<f32>,
        scales: Option<&Bound<'py, PyAny>>,
        wmf_radius: Option<usize>,
        margin: Option<usize>,
        lr_fill: bool,
        upscaled_pass: Option<&str>,
    ) -> PyResult<Pair<'py>> {
        let s = settings(
            py,
            min_disp,
            max_disp,
            scales,
            wmf_radius,
            Some(tile),
            margin,
            lr_fill,
            upscaled_pass,
        )?;
        let f = facts.scene();
        let run = || -> cbem_runner::Result<_> {
            let views = Views::with_facts(&left, &right, &f)?;
            let mut m = self.inner.lock().unwrap_or_else(|p| p.into_inner());
            m.match_tile(views, &s, cols, rows)
        };
        let (d, sc) = py.detach(run).map_err(|e| py_err(py, e))?;
        Ok((to_array(py, d)?, to_array(py, sc)?))
    }

    /// Runs `cbem-run infer` on files; returns the report as a JSON text.
    #[pyo3(signature = (left, right, out, score=None, preview=None, right_out=None, lr_mask=None, min_disp=None, max_disp=None, scales=None, wmf_radius=None, tile=None, margin=None, lr_fill=false, upscaled_pass=None))]
    #[allow(clippy::too_many_arguments)] // the documented keyword arguments, one each
    fn match_files(
        &self,
        py: Python<'_>,
        left: PathBuf,
        right: PathBuf,
        out: PathBuf,
        score: Option<PathBuf>,
        preview: Option<PathBuf>,
        right_out: Option<PathBuf>,
        lr_mask: Option<PathBuf>,
        min_disp: Option<f32>,
        max_disp: Option<f32>,
        scales: Option<&Bound<'_, PyAny>>,
        wmf_radius: Option<usize>,
        tile: Option<usize>,
        margin: Option<usize>,
        lr_fill: bool,
        upscaled_pass: Option<&str>,
    ) -> PyResult<String> {
        let settings = settings(
            py,
            min_disp,
            max_disp,
            scales,
            wmf_radius,
            tile,
            margin,
            lr_fill,
            upscaled_pass,
        )?;
        let job = Job {
            model: self.path.clone(),
            left,
            right,
            out,
            score,
            right_out,
            lr_mask,
            preview,
            settings,
            conv3d: Default::default(),
        };
        let report = py
            .detach(|| {
                let mut m = self.inner.lock().unwrap_or_else(|p| p.into_inner());
                m.infer(&job)
            })
            .map_err(|e| py_err(py, e))?;
        warn_all(py, &report.warnings)?;
        serde_json::to_string(&report).map_err(|e| input_err(py, format!("report: {e}")))
    }
}

/// The runner's warnings about a pair as Python `UserWarning`s (what the CLI prints on stderr).
fn warn_all(py: Python<'_>, warnings: &[String]) -> PyResult<()> {
    let category = py.get_type::<pyo3::exceptions::PyUserWarning>();
    for w in warnings {
        let msg = std::ffi::CString::new(w.replace('\0', " "))
            .map_err(|e| input_err(py, format!("warning text: {e}")))?;
        PyErr::warn(py, category.as_any(), &msg, 2)?;
    }
    Ok(())
}

/// A plane as an H x W float32 array.
fn to_array(py: Python<'_>, p: Plane) -> PyResult<Bound<'_, PyArray2<f32>>> {
    Array2::from_shape_vec((p.height, p.width), p.data)
        .map(|a| a.into_pyarray(py))
        .map_err(|e| input_err(py, format!("output shape: {e}")))
}

/// A pair's whole-scene facts as Python sees them: (width, height, left mean, left std, right
/// mean, right std, masked pixels).
type Facts = (usize, usize, f32, f32, f32, f32, u64);

trait AsScene {
    fn scene(&self) -> SceneFacts;
}

impl AsScene for Facts {
    fn scene(&self) -> SceneFacts {
        let &(w, h, ml, sl, mr, sr, masked) = self;
        SceneFacts {
            size: (w, h),
            stats: (
                ViewStats { mean: ml, std: sl },
                ViewStats { mean: mr, std: sr },
            ),
            masked,
        }
    }
}

/// Scans both views of a pair (one streaming pass each: every chunk decoded, NaN and size
/// checked) and returns their facts for `match_tile`.
#[pyfunction]
fn scan_scene(py: Python<'_>, left: PathBuf, right: PathBuf) -> PyResult<Facts> {
    let f = py
        .detach(|| Views::open(&left, &right).map(|v| v.facts()))
        .map_err(|e| py_err(py, e))?;
    let (l, r) = f.stats;
    Ok((f.size.0, f.size.1, l.mean, l.std, r.mean, r.std, f.masked))
}

/// A float32 tiled GeoTIFF written tile by tile in any order, with GDAL_NODATA -999 and the
/// georeferencing of `like` (the left view); moved into place by `finish`, removed if dropped
/// unfinished.
#[pyclass(module = "cbem._native", name = "TileSink")]
struct TileSink {
    writer: Mutex<Option<TileWriter>>,
    path: PathBuf,
}

#[pymethods]
impl TileSink {
    /// Creates the temporary file next to `path` for a `width` x `height` scene cut into tiles
    /// of `tile` px (rounded up to the multiple of 16 TIFF needs).
    #[new]
    fn new(
        py: Python<'_>,
        path: PathBuf,
        like: PathBuf,
        width: usize,
        height: usize,
        tile: usize,
    ) -> PyResult<Self> {
        let run = || -> cbem_runner::Result<TileWriter> {
            cbem_runner::infer::job::check_output_parent(&path, OutputKind::Disparity)?;
            let geo = Source::open(&like)?.geo;
            let t = (tiff_tile(tile, width), tiff_tile(tile, height));
            Ok(TileWriter::create(
                &path,
                width,
                height,
                t,
                SampleType::F32,
                Some(NODATA_TEXT),
                geo.as_ref(),
            )?)
        };
        let w = py.detach(run).map_err(|e| py_err(py, e))?;
        Ok(TileSink {
            writer: Mutex::new(Some(w)),
            path,
        })
    }

    /// Writes the rectangle `data` (H x W float32) with its top-left pixel at (x0, y0).
    fn put(
        &self,
        py: Python<'_>,
        x0: usize,
        y0: usize,
        data: PyReadonlyArrayDyn<'_, f32>,
    ) -> PyResult<()> {
        let shape = data.shape().to_vec();
        let [h, w] = shape[..] else {
            return Err(input_err(
                py,
                format!("a tile must be H x W, got shape {shape:?}"),
            ));
        };
        let v: Vec<f32> = data.as_array().iter().copied().collect();
        let mut g = self.writer.lock().unwrap_or_else(|p| p.into_inner());
        let wr = g
            .as_mut()
            .ok_or_else(|| input_err(py, format!("{} is already finished", self.path.display())))?;
        wr.put_f32(x0, y0, w, h, &v)
            .map_err(|e| py_err(py, Error::Data(e)))
    }

    /// Moves the finished file into place (an error if a tile is missing).
    fn finish(&self, py: Python<'_>) -> PyResult<()> {
        let w = self.writer.lock().unwrap_or_else(|p| p.into_inner()).take();
        match w {
            Some(w) => py
                .detach(|| w.finish())
                .map_err(|e| py_err(py, Error::Data(e))),
            None => Err(input_err(
                py,
                format!("{} is already finished", self.path.display()),
            )),
        }
    }

    /// Removes the temporary file without finishing.
    fn abort(&self) {
        drop(self.writer.lock().unwrap_or_else(|p| p.into_inner()).take());
    }
}

/// The model folder `cbem-run` uses when none is named.
#[pyfunction]
fn default_model_dir(py: Python<'_>) -> PyResult<PathBuf> {
    cbem_runner::ort::default_model_dir().map_err(|e| py_err(py, e))
}

/// The graph contract values the Python side shares with the runner.
fn contract(py: Python<'_>) -> PyResult<Bound<'_, PyDict>> {
    let d = PyDict::new(py);
    d.set_item("invalid", cbem_core::contract::INVALID_DISP)?;
    d.set_item("std_eps", cbem_core::contract::STD_EPS)?;
    Ok(d)
}

#[pymodule]
fn _native(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<NativeModel>()?;
    m.add_class::<TileSink>()?;
    m.add_function(wrap_pyfunction!(default_model_dir, m)?)?;
    m.add_function(wrap_pyfunction!(scan_scene, m)?)?;
    m.add("CONTRACT", contract(m.py())?)?;
    m.add("VERSION", env!("CARGO_PKG_VERSION"))?;
    Ok(())
}
