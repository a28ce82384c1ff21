//! `objloc._objloc`: the Rust core and client as a Python module. The typed
//! Python API (numpy arrays, dataclasses) is `python/objloc/__init__.py`;
//! this file only converts: every rule stays in objloc-core, objloc-client
//! and the server.

use std::path::Path;
use std::sync::Arc;
use std::time::{Duration, Instant};

use objloc_client::upload::{upload_drives, AckLog};
use objloc_client::{keyframe_message, ClientError, LocalMap, LocalizeStream, ObjlocClient};
use objloc_core::codec::{decode, encode, Codec, CompactParams};
use objloc_core::extract::{extract_objects, ExtractParams};
use objloc_core::geo::Enu;
use objloc_core::io::{parse_labels, parse_scan, pose_from_row_major, LabelFormat};
use objloc_core::keyframe::KeyframeUpload;
use objloc_core::landmark::Window;
use objloc_core::{Class, ClassFilter, Object, ObjectSet, Pose};
use objloc_proto::v1 as pb;
use prost::Message;
use pyo3::create_exception;
use pyo3::exceptions::{PyException, PyValueError};
use pyo3::prelude::*;
use pyo3::types::{PyBytes, PyDict};

create_exception!(_objloc, ObjlocError, PyException, "Base of objloc's errors.");
create_exception!(
    _objloc,
    ServerError,
    ObjlocError,
    "The server refused or failed a call: args are (message, gRPC code name)."
);
create_exception!(_objloc, ConnectError, ObjlocError, "The server could not be reached.");

fn client_error(e: ClientError) -> PyErr {
    match e {
        ClientError::Server { code, message } => ServerError::new_err((message, format!("{code:?}"))),
        ClientError::Connect(m) => ConnectError::new_err(m),
        other => ObjlocError::new_err(other.to_string()),
    }
}

/// An object set (the native half of `objloc.ObjectSet`).
#[pyclass(name = "NativeObjectSet", module = "objloc._objloc", frozen)]
#[derive(Clone)]
struct PySet {
    inner: ObjectSet,
}

fn codec_named(name: &str) -> PyResult<Codec> {
    match name {
        "compact" => Ok(Codec::Compact(CompactParams::default())),
        "wire13" => Ok(Codec::Wire13),
        other => Err(PyValueError::new_err(format!("unknown codec {other:?}: use \"compact\" or \"wire13\""))),
    }
}

#[pymethods]
impl PySet {
    /// A set from centroids (metres, the scan's LiDAR frame) and SemanticKITTI class ids.
    #[staticmethod]
    fn from_lists(xyz: Vec<[f64; 3]>, classes: Vec<u16>) -> PyResult<PySet> {
        if xyz.len() != classes.len() {
            return Err(PyValueError::new_err(format!(
                "{} centroids but {} classes: one class per centroid",
                xyz.len(),
                classes.len()
            )));
        }
        let mut objects = Vec::with_capacity(xyz.len());
        for (i, (p, id)) in xyz.iter().zip(&classes).enumerate() {
            if p.iter().any(|v| !v.is_finite() || v.abs() > f64::from(f32::MAX)) {
                return Err(PyValueError::new_err(format!("object {i}: centroid {p:?} is not a finite position")));
            }
            let class = Class::from_id(*id).ok_or_else(|| {
                PyValueError::new_err(format!(
                    "object {i}: {id} is not a SemanticKITTI class id of the label set (e.g. 10 car, 71 trunk, 80 pole)"
                ))
            })?;
            objects.push(Object { position_m: p.map(|v| v as f32), class });
        }
        Ok(PySet { inner: ObjectSet::new(objects) })
    }

    /// The set's bytes in `codec` ("compact" or "wire13"), as objloc-core writes them.
    fn encode<'py>(&self, py: Python<'py>, codec: &str) -> PyResult<Bound<'py, PyBytes>> {
        let bytes = encode(&self.inner, codec_named(codec)?).map_err(|e| PyValueError::new_err(e.to_string()))?;
        Ok(PyBytes::new(py, &bytes))
    }

    /// A set from bytes of either codec.
    #[staticmethod]
    fn decode(data: &[u8]) -> PyResult<PySet> {
        decode(data).map(|inner| PySet { inner }).map_err(|e| PyValueError::new_err(e.to_string()))
    }

    /// Centroids, metres.
    fn xyz(&self) -> Vec<[f64; 3]> {
        self.inner.objects.iter().map(|o| o.position_m.map(f64::from)).collect()
    }

    /// SemanticKITTI class ids.
    fn classes(&self) -> Vec<u16> {
        self.inner.objects.iter().map(|o| o.class.id()).collect()
    }

    /// Class names.
    fn class_names(&self) -> Vec<&'static str> {
        self.inner.objects.iter().map(|o| o.class.name()).collect()
    }

    /// Version of the label set the classes belong to.
    #[getter]
    fn label_set_version(&self) -> u16 {
        self.inner.label_set_version
    }

    fn __len__(&self) -> usize {
        self.inner.len()
    }
}

/// Extracts objects from a labelled scan: `points` the bytes of N×4 float32
/// (x, y, z, remission: a KITTI `.bin`), `labels` of N uint32 (a
/// SemanticKITTI `.label`). The GIL is released while DBSCAN runs.
#[pyfunction]
#[pyo3(signature = (points, labels, label_format = "auto", classes = "static"))]
fn extract(py: Python<'_>, points: &[u8], labels: &[u8], label_format: &str, classes: &str) -> PyResult<PySet> {
    let format = match label_format {
        "auto" => LabelFormat::Auto,
        "raw" => LabelFormat::Raw,
        "train" => LabelFormat::Train,
        other => return Err(PyValueError::new_err(format!("label_format {other:?}: use auto, raw or train"))),
    };
    let filter = match classes {
        "static" => ClassFilter::Static,
        "all" => ClassFilter::All,
        other => return Err(PyValueError::new_err(format!("classes {other:?}: use static or all"))),
    };
    let params = ExtractParams { classes: filter, ..ExtractParams::default() };
    let scan = parse_scan(Path::new("points"), points).map_err(|e| PyValueError::new_err(e.to_string()))?;
    let labels = parse_labels(Path::new("labels"), labels, scan.points_m.len(), format)
        .map_err(|e| PyValueError::new_err(e.to_string()))?;
    let inner = py.detach(|| extract_objects(&scan, &labels, &params));
    Ok(PySet { inner })
}

/// The fingerprint (16 hex digits) of the default extraction parameters.
#[pyfunction]
fn extraction_fingerprint() -> String {
    ExtractParams::fingerprint_text(ExtractParams::default().fingerprint())
}

/// WGS84 (lat, lon) of a point `east_m`, `north_m` from `origin` (lat, lon)
/// in its local tangent plane (the frame of a map file's and a bag's poses).
#[pyfunction]
fn to_geodetic(origin: (f64, f64), east_m: f64, north_m: f64) -> (f64, f64) {
    Enu { lat0: origin.0, lon0: origin.1 }.to_geodetic(east_m, north_m)
}

/// (east, north) metres of `lat`, `lon` in the tangent plane at `origin`.
#[pyfunction]
fn to_enu(origin: (f64, f64), lat: f64, lon: f64) -> (f64, f64) {
    Enu { lat0: origin.0, lon0: origin.1 }.to_enu(lat, lon)
}

fn pose_of(values: &[f64]) -> PyResult<Pose> {
    pose_from_row_major(values).map_err(|e| PyValueError::new_err(format!("pose: {e}")))
}

/// The vehicle's last metres of scans (objloc-core's LocalMap).
#[pyclass(name = "NativeLocalMap", module = "objloc._objloc")]
struct PyLocalMap {
    inner: LocalMap,
}

#[pymethods]
impl PyLocalMap {
    #[new]
    fn new(window_m: f64, odometry_sigma_pct: f64) -> PyResult<PyLocalMap> {
        // What the server would refuse is refused here (LocalMap::new panics on a length ≤ 0).
        Window { window_m, scans: 1, odometry_sigma_pct }.check().map_err(PyValueError::new_err)?;
        Ok(PyLocalMap { inner: LocalMap::new(window_m).with_odometry_sigma_pct(odometry_sigma_pct) })
    }

    /// Adds a scan with its pose (16 numbers, row-major 4×4) in the odometry frame.
    fn add(&mut self, objects: &PySet, pose: Vec<f64>) -> PyResult<()> {
        let pose = pose_of(&pose)?;
        self.inner.add(&objects.inner, pose);
        Ok(())
    }

    /// The window fused into the latest scan's frame.
    fn query(&self) -> PySet {
        PySet { inner: self.inner.query() }
    }

    /// (window_m, scans, odometry_sigma_pct) as a request states them.
    fn window(&self) -> (f64, u32, f64) {
        let w = self.inner.window();
        (w.window_m, w.scans, w.odometry_sigma_pct)
    }

    /// Travel the kept scans span, metres.
    fn span_m(&self) -> f64 {
        self.inner.span_m()
    }

    fn __len__(&self) -> usize {
        self.inner.scans()
    }
}

/// An answer's fields as the dict `objloc.Answer` is made from.
fn answer_dict<'py>(
    py: Python<'py>,
    r: &pb::LocalizeResponse,
    latency_ms: f64,
    request_bytes: usize,
    response_bytes: usize,
) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    let localised = r.status == pb::localize_response::Status::Localised as i32;
    d.set_item("status", if localised { "localised" } else { "not_localised" })?;
    d.set_item("reason", &r.reason)?;
    d.set_item("reason_code", &r.reason_code)?;
    d.set_item("t_tile_from_vehicle", r.t_tile_from_vehicle.clone())?;
    d.set_item("tile", &r.tile)?;
    d.set_item("lat", r.lat)?;
    d.set_item("lon", r.lon)?;
    d.set_item("heading_deg", r.heading_deg)?;
    d.set_item("covariance", (r.covariance.len() == 36).then(|| r.covariance.clone()))?;
    d.set_item("confidence", r.confidence)?;
    d.set_item("inliers", r.inliers)?;
    d.set_item("rmse_m", r.rmse_m)?;
    d.set_item("log10_nfa", r.log10_nfa)?;
    d.set_item("fix_error_m", r.fix_error_m)?;
    d.set_item("fix_inconsistent", r.fix_inconsistent)?;
    d.set_item("map_version", r.map_version)?;
    d.set_item("server_ms", r.server_ms)?;
    d.set_item("latency_ms", latency_ms)?;
    d.set_item("request_bytes", request_bytes)?;
    d.set_item("response_bytes", response_bytes)?;
    d.set_item("request_id", &r.request_id)?;
    let matches: Vec<[f64; 4]> = r.matches.iter().map(|m| [m.x, m.y, m.z, f64::from(m.class)]).collect();
    d.set_item("matches", matches)?;
    Ok(d)
}

/// The request for `objects` at `fix`.
fn request(objects: &PySet, fix: &FixArgs, codec: &str, request_id: String) -> PyResult<pb::LocalizeRequest> {
    let gps = pb::GpsFix { lat: fix.lat, lon: fix.lon, accuracy_m: fix.accuracy_m, heading_deg: fix.heading_deg };
    // What vehicles send: the compact codec at the query step (as `objloc localize` sends it).
    let codec = match codec_named(codec)? {
        Codec::Compact(_) => Codec::Compact(CompactParams::query()),
        other => other,
    };
    let mut req = ObjlocClient::localize_request(&objects.inner, codec, gps, request_id).map_err(client_error)?;
    req.return_matches = fix.return_matches;
    req.attitude = match (fix.roll_deg, fix.pitch_deg) {
        (Some(roll_deg), Some(pitch_deg)) => {
            Some(pb::Attitude { roll_deg, pitch_deg, sigma_deg: fix.attitude_sigma_deg })
        }
        (None, None) if fix.attitude_sigma_deg.is_none() => None,
        _ => {
            return Err(PyValueError::new_err(
                "attitude: give roll_deg and pitch_deg together (attitude_sigma_deg only with them)",
            ))
        }
    };
    Ok(req)
}

/// An open LocalizeStream (`Client.stream()`).
#[pyclass(name = "NativeStream", module = "objloc._objloc")]
struct PyStream {
    rt: Arc<tokio::runtime::Runtime>,
    stream: LocalizeStream,
}

#[pymethods]
impl PyStream {
    /// Sends a scan with its odometry pose (16 numbers, row-major) and
    /// returns the answer's dict; an item the server refused raises
    /// ServerError (the stream goes on).
    #[pyo3(signature = (objects, pose, fix, window_m = 30.0, odometry_sigma_pct = 1.0, codec = "compact", request_id = String::new()))]
    #[allow(clippy::too_many_arguments)]
    fn localize<'py>(
        &mut self,
        py: Python<'py>,
        objects: &PySet,
        pose: Vec<f64>,
        fix: FixArgs,
        window_m: f64,
        odometry_sigma_pct: f64,
        codec: &str,
        request_id: String,
    ) -> PyResult<Bound<'py, PyDict>> {
        pose_of(&pose)?;
        let mut req = request(objects, &fix, codec, request_id)?;
        req.odometry = Some(pb::StreamOdometry {
            t_odom_from_vehicle: pose,
            window_m: Some(window_m),
            odometry_sigma_pct: Some(odometry_sigma_pct),
        });
        let request_bytes = req.encoded_len() + 5;
        let t = Instant::now();
        let (stream, rt) = (&mut self.stream, &self.rt);
        let r = py.detach(|| rt.block_on(stream.localize(req))).map_err(client_error)?;
        let latency_ms = t.elapsed().as_secs_f64() * 1e3;
        if let Some(e) = &r.error {
            return Err(ServerError::new_err((e.message.clone(), format!("{:?}", tonic::Code::from_i32(e.code)))));
        }
        answer_dict(py, &r, latency_ms, request_bytes, r.encoded_len() + 5)
    }
}

/// A connection to one objloc server (objloc-client inside, its own runtime).
#[pyclass(name = "NativeClient", module = "objloc._objloc")]
struct PyClient {
    rt: Arc<tokio::runtime::Runtime>,
    client: ObjlocClient,
}

/// What a localisation request carries besides the objects.
#[derive(FromPyObject)]
#[pyo3(from_item_all)]
struct FixArgs {
    lat: f64,
    lon: f64,
    accuracy_m: Option<f64>,
    heading_deg: Option<f64>,
    roll_deg: Option<f64>,
    pitch_deg: Option<f64>,
    attitude_sigma_deg: Option<f64>,
    return_matches: bool,
}

#[pymethods]
impl PyClient {
    #[new]
    #[pyo3(signature = (url, token = None, timeout_s = 10.0))]
    fn new(py: Python<'_>, url: &str, token: Option<String>, timeout_s: f64) -> PyResult<PyClient> {
        if !(timeout_s.is_finite() && timeout_s > 0.0) {
            return Err(PyValueError::new_err(format!("timeout_s {timeout_s}: a positive number of seconds")));
        }
        let rt = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .map_err(|e| ObjlocError::new_err(format!("cannot start the client's runtime: {e}")))?;
        let deadline = Duration::from_secs_f64(timeout_s);
        let client = py.detach(|| rt.block_on(ObjlocClient::connect(url, deadline))).map_err(client_error)?;
        let client = match token {
            Some(t) => client.with_token(t),
            None => client,
        };
        Ok(PyClient { rt: Arc::new(rt), client })
    }

    /// Localises `objects` (with `window`: a local map's query) at a fix.
    /// Returns the answer's fields as a dict (objloc.Answer wraps it).
    #[pyo3(signature = (objects, fix, window = None, codec = "compact", request_id = String::new()))]
    fn localize<'py>(
        &mut self,
        py: Python<'py>,
        objects: &PySet,
        fix: FixArgs,
        window: Option<(f64, u32, f64)>,
        codec: &str,
        request_id: String,
    ) -> PyResult<Bound<'py, PyDict>> {
        let mut req = request(objects, &fix, codec, request_id)?;
        req.window =
            window.map(|(window_m, scans, odometry_sigma_pct)| pb::QueryWindow { window_m, scans, odometry_sigma_pct });
        let t = Instant::now();
        let (client, rt) = (&mut self.client, &self.rt);
        let answer = py.detach(|| rt.block_on(client.localize(req))).map_err(client_error)?;
        let latency_ms = t.elapsed().as_secs_f64() * 1e3;
        answer_dict(py, &answer.response, latency_ms, answer.request_bytes, answer.response_bytes)
    }

    /// Opens a LocalizeStream: the server keeps its window of the scans sent
    /// with their odometry.
    fn stream(&mut self, py: Python<'_>) -> PyResult<PyStream> {
        let (client, rt) = (&mut self.client, &self.rt);
        let stream = py.detach(|| rt.block_on(client.open_stream())).map_err(client_error)?;
        Ok(PyStream { rt: self.rt.clone(), stream })
    }

    /// Uploads one drive's keyframes — (id, objects, 4×4 pose in an ENU
    /// frame at `origin`) — in batches and ends the drive; returns the
    /// keyframes sent (a conflicting batch raises ServerError, "AlreadyExists").
    #[pyo3(signature = (drive, keyframes, origin, batch = 50))]
    fn upload(
        &mut self,
        py: Python<'_>,
        drive: &str,
        keyframes: Vec<(u64, PyRef<'_, PySet>, Vec<f64>)>,
        origin: (f64, f64),
        batch: usize,
    ) -> PyResult<usize> {
        if batch == 0 {
            return Err(PyValueError::new_err("batch: at least one keyframe per request"));
        }
        let origin = Enu { lat0: origin.0, lon0: origin.1 };
        let mut messages = Vec::with_capacity(keyframes.len());
        for (id, set, pose) in &keyframes {
            let bytes = encode(&set.inner, Codec::Wire13).map_err(|e| PyValueError::new_err(format!("{id}: {e}")))?;
            let pose = pose_of(pose).map_err(|e| PyValueError::new_err(format!("keyframe {id}: {e}")))?;
            messages.push(keyframe_message(&KeyframeUpload::at_pose(drive, *id, bytes, &pose, &origin)));
        }
        let mut log = AckLog::in_memory();
        let (client, rt) = (&mut self.client, &self.rt);
        let report = py
            .detach(|| rt.block_on(upload_drives(client, &messages, batch, &mut log, |_| ())))
            .map_err(client_error)?;
        if !report.conflicts.is_empty() {
            // A conflicting batch wrote nothing and left the drive open: the caller must know.
            return Err(ServerError::new_err((report.conflicts.join("; "), "AlreadyExists".to_string())));
        }
        Ok(report.sent)
    }

    /// The server's map totals.
    fn stats<'py>(&mut self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let (client, rt) = (&mut self.client, &self.rt);
        let s = py.detach(|| rt.block_on(client.stats())).map_err(client_error)?;
        let d = PyDict::new(py);
        d.set_item("map_kind", s.map_kind)?;
        d.set_item("tiles", s.tiles)?;
        d.set_item("keyframes", s.keyframes)?;
        d.set_item("landmarks", s.landmarks)?;
        d.set_item("mapped_km", s.mapped_km)?;
        d.set_item("map_bytes", s.map_bytes)?;
        d.set_item("map_bytes_per_km", s.map_bytes_per_km)?;
        d.set_item("map_id", s.map_id)?;
        d.set_item("map_digest", s.map_digest)?;
        d.set_item("open_drives", s.open_drives)?;
        d.set_item("drives", s.drives)?;
        d.set_item("label_set_version", s.label_set_version)?;
        Ok(d)
    }
}

#[pymodule]
fn _objloc(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<PySet>()?;
    m.add_class::<PyLocalMap>()?;
    m.add_class::<PyClient>()?;
    m.add_class::<PyStream>()?;
    m.add_function(wrap_pyfunction!(extract, m)?)?;
    m.add_function(wrap_pyfunction!(extraction_fingerprint, m)?)?;
    m.add_function(wrap_pyfunction!(to_geodetic, m)?)?;
    m.add_function(wrap_pyfunction!(to_enu, m)?)?;
    m.add("ObjlocError", m.py().get_type::<ObjlocError>())?;
    m.add("ServerError", m.py().get_type::<ServerError>())?;
    m.add("ConnectError", m.py().get_type::<ConnectError>())?;
    Ok(())
}
