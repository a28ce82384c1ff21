"""objloc for vehicles that live in Python.

Object sets and their two codecs, extraction from a labelled scan, the local
map a vehicle sends (its last metres of scans fused with odometry), and a
client of an objloc server — all from the Rust core (objloc-core,
objloc-client) inside this package; numpy in and out.

    import objloc
    client = objloc.Client("http://127.0.0.1:50051")
    answer = client.localize(objloc.ObjectSet.from_arrays(xyz, classes), lat, lon)
    if answer.localised:
        print(answer.lat, answer.lon, answer.heading_deg)
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable, Optional, Sequence, Tuple, Union

import numpy as np

from . import _objloc
from ._objloc import ConnectError, ObjlocError, ServerError, to_enu, to_geodetic

__all__ = [
    "Answer",
    "Client",
    "ConnectError",
    "LocalMap",
    "ObjectSet",
    "ObjlocError",
    "ServerError",
    "Stream",
    "extract",
    "extraction_fingerprint",
    "to_enu",
    "to_geodetic",
]

#: The codecs `ObjectSet.encode` writes: "compact" (~4.7 B/object, 1 cm; what
#: vehicles send) and "wire13" (the paper's 13 B/object).
CODECS = ("compact", "wire13")


def _pose_values(pose: np.ndarray) -> list:
    """A 4×4 rigid transform as the 16 row-major numbers the core takes."""
    a = np.asarray(pose, dtype=np.float64)
    if a.shape != (4, 4):
        raise ValueError(f"a pose is a 4×4 matrix, not an array of shape {a.shape}")
    return a.reshape(16).tolist()


class ObjectSet:
    """The objects of one scan: centroids (N×3, metres, the scan's LiDAR
    frame) and SemanticKITTI class ids (N)."""

    __slots__ = ("_native",)

    def __init__(self, native: "_objloc.NativeObjectSet"):
        self._native = native

    @classmethod
    def from_arrays(cls, xyz: np.ndarray, classes: Sequence[int]) -> "ObjectSet":
        """A set from N×3 centroids and N SemanticKITTI ids (10 car, 71 trunk, 80 pole, …)."""
        a = np.asarray(xyz, dtype=np.float64)
        if a.ndim != 2 or a.shape[1] != 3:
            raise ValueError(f"xyz is N×3, not an array of shape {a.shape}")
        c = np.asarray(classes)
        if c.ndim != 1 or (c.size and not np.issubdtype(c.dtype, np.integer)):
            raise ValueError("classes is a 1-D array of integer SemanticKITTI ids")
        return cls(_objloc.NativeObjectSet.from_lists(a.tolist(), c.astype(np.int64).tolist()))

    @classmethod
    def decode(cls, data: bytes) -> "ObjectSet":
        """A set from the bytes of either codec (as `encode` or objloc-core write them)."""
        return cls(_objloc.NativeObjectSet.decode(bytes(data)))

    def encode(self, codec: str = "compact") -> bytes:
        """The set's bytes: "compact" or "wire13", byte for byte what objloc-core writes."""
        return self._native.encode(codec)

    @property
    def xyz(self) -> np.ndarray:
        """Centroids, N×3 float64, metres."""
        return np.asarray(self._native.xyz(), dtype=np.float64).reshape(-1, 3)

    @property
    def classes(self) -> np.ndarray:
        """SemanticKITTI class ids, N uint16."""
        return np.asarray(self._native.classes(), dtype=np.uint16)

    @property
    def class_names(self) -> list:
        """Class names (car, trunk, pole, …)."""
        return self._native.class_names()

    @property
    def label_set_version(self) -> int:
        return self._native.label_set_version

    def __len__(self) -> int:
        return len(self._native)

    def __repr__(self) -> str:
        counts: dict = {}
        for name in self.class_names:
            counts[name] = counts.get(name, 0) + 1
        return f"ObjectSet({len(self)} objects: {counts})"


def extract(
    points: np.ndarray, labels: np.ndarray, label_format: str = "auto", classes: str = "static"
) -> ObjectSet:
    """Objects of a labelled scan (DBSCAN per class, objloc-core's defaults).

    points: N×4 float32 (x, y, z, remission), a KITTI `.bin` as an array;
    labels: N uint32, SemanticKITTI `.label` values ("raw") or 0–18 training
    ids ("train"), or "auto"; classes: "static" (the paper's set) or "all".
    """
    p = np.ascontiguousarray(points, dtype="<f4")
    if p.ndim != 2 or p.shape[1] != 4:
        raise ValueError(f"points is N×4 (x, y, z, remission), not an array of shape {p.shape}")
    lab = np.ascontiguousarray(labels)
    if lab.ndim != 1 or lab.shape[0] != p.shape[0]:
        raise ValueError(f"labels is one value per point: {lab.shape} for {p.shape[0]} points")
    if not np.issubdtype(lab.dtype, np.integer):
        raise ValueError("labels are integers (SemanticKITTI ids)")
    return ObjectSet(
        _objloc.extract(p.tobytes(), lab.astype("<u4").tobytes(), label_format=label_format, classes=classes)
    )


def extraction_fingerprint() -> str:
    """The fingerprint (16 hex digits) of `extract`'s parameters, as a map records it."""
    return _objloc.extraction_fingerprint()


class LocalMap:
    """The road the vehicle just drove: its last `window_m` metres of scans,
    each with its pose in the vehicle's odometry frame, fused into the latest
    scan's frame. Send it with `Client.localize(local_map, …)`: the answer is
    the latest scan's pose."""

    __slots__ = ("_native",)

    def __init__(self, window_m: float = 30.0, odometry_sigma_pct: float = 1.0):
        self._native = _objloc.NativeLocalMap(float(window_m), float(odometry_sigma_pct))

    def add(self, objects: ObjectSet, pose: np.ndarray) -> None:
        """Adds a scan: its objects and its 4×4 pose in the odometry frame."""
        self._native.add(objects._native, _pose_values(pose))

    def query(self) -> ObjectSet:
        """The window fused into one set in the latest scan's frame."""
        return ObjectSet(self._native.query())

    @property
    def span_m(self) -> float:
        """Travel the kept scans span, metres."""
        return self._native.span_m()

    def __len__(self) -> int:
        return len(self._native)


@dataclass(frozen=True)
class Answer:
    """A server's answer: `status` "localised" or "not_localised", with the
    server's `reason` (text) and `reason_code` (no_map_here, not_significant,
    ambiguous, …) when not. `t_tile_from_vehicle` is in the ENU frame of `tile`
    (x east, y north, z up, at the tile's centre); `covariance` is over x, y,
    z, roll, pitch, yaw (m², rad²) or None when unknown."""

    status: str
    reason: str
    reason_code: str
    t_tile_from_vehicle: Optional[np.ndarray]
    tile: str
    lat: float
    lon: float
    heading_deg: float
    covariance: Optional[np.ndarray]
    confidence: float
    inliers: int
    rmse_m: float
    log10_nfa: Optional[float]
    fix_error_m: Optional[float]
    fix_inconsistent: bool
    map_version: int
    server_ms: float
    latency_ms: float
    request_bytes: int
    response_bytes: int
    request_id: str
    #: With return_matches (a landmark map): the landmarks the pose matched, N×3 in the tile frame…
    matches: np.ndarray
    #: …and their SemanticKITTI ids.
    match_classes: np.ndarray

    @property
    def localised(self) -> bool:
        return self.status == "localised"

    @classmethod
    def _from(cls, d: dict) -> "Answer":
        pose = d["t_tile_from_vehicle"]
        cov = d["covariance"]
        d = dict(d)
        d["t_tile_from_vehicle"] = np.asarray(pose, dtype=np.float64).reshape(4, 4) if len(pose) == 16 else None
        d["covariance"] = None if cov is None else np.asarray(cov, dtype=np.float64).reshape(6, 6)
        m = np.asarray(d["matches"], dtype=np.float64).reshape(-1, 4)
        d["matches"], d["match_classes"] = m[:, :3], m[:, 3].astype(np.uint16)
        return cls(**d)


def _fix(lat, lon, accuracy_m, heading_deg, roll_deg, pitch_deg, attitude_sigma_deg, return_matches) -> dict:
    return {
        "return_matches": bool(return_matches),
        "lat": float(lat),
        "lon": float(lon),
        "accuracy_m": accuracy_m,
        "heading_deg": heading_deg,
        "roll_deg": roll_deg,
        "pitch_deg": pitch_deg,
        "attitude_sigma_deg": attitude_sigma_deg,
    }


class Stream:
    """An open LocalizeStream (`Client.stream()`): one answer per scan, in
    order. The server fuses the scans of the last `window_m` metres with
    their odometry poses and localises that; the answer is this scan's pose.
    A scan the server refuses raises ServerError and the stream goes on."""

    def __init__(self, native: "_objloc.NativeStream"):
        self._native = native

    def localize(
        self,
        objects: ObjectSet,
        pose: np.ndarray,
        lat: float,
        lon: float,
        accuracy_m: Optional[float] = None,
        window_m: float = 30.0,
        odometry_sigma_pct: float = 1.0,
        roll_deg: Optional[float] = None,
        pitch_deg: Optional[float] = None,
        attitude_sigma_deg: Optional[float] = None,
        heading_deg: Optional[float] = None,
        codec: str = "compact",
        request_id: str = "",
        return_matches: bool = False,
    ) -> Answer:
        """Sends a scan's objects with its 4×4 pose in the odometry frame at a GNSS fix."""
        fix = _fix(lat, lon, accuracy_m, heading_deg, roll_deg, pitch_deg, attitude_sigma_deg, return_matches)
        d = self._native.localize(
            objects._native, _pose_values(pose), fix, window_m=float(window_m),
            odometry_sigma_pct=float(odometry_sigma_pct), codec=codec, request_id=request_id,
        )
        return Answer._from(d)


class Client:
    """A connection to an objloc server's gRPC endpoint (e.g.
    "http://127.0.0.1:50051"). Calls block (the GIL released) with a
    deadline of `timeout_s`; transient failures are retried. One Client per
    thread. Refusals of a call raise ServerError (args: message, gRPC code);
    an answer that does not localise is an Answer with status
    "not_localised" and its reason."""

    def __init__(self, url: str, token: Optional[str] = None, timeout_s: float = 10.0):
        self._native = _objloc.NativeClient(url, token=token, timeout_s=float(timeout_s))

    def localize(
        self,
        objects: Union[ObjectSet, LocalMap],
        lat: float,
        lon: float,
        accuracy_m: Optional[float] = None,
        roll_deg: Optional[float] = None,
        pitch_deg: Optional[float] = None,
        attitude_sigma_deg: Optional[float] = None,
        heading_deg: Optional[float] = None,
        codec: str = "compact",
        request_id: str = "",
        return_matches: bool = False,
    ) -> Answer:
        """Localises a scan's objects, or a LocalMap's window, at a GNSS fix
        (WGS84 degrees; `accuracy_m` its stated 1-σ). `codec` "compact" sends
        the compact codec at the query step (3 cm, what `objloc localize`
        sends), "wire13" the paper's 13 B/object."""
        window = None
        if isinstance(objects, LocalMap):
            window = objects._native.window()
            objects = objects.query()
        if not isinstance(objects, ObjectSet):
            raise TypeError("objects is an objloc.ObjectSet or an objloc.LocalMap")
        fix = _fix(lat, lon, accuracy_m, heading_deg, roll_deg, pitch_deg, attitude_sigma_deg, return_matches)
        d = self._native.localize(objects._native, fix, window=window, codec=codec, request_id=request_id)
        return Answer._from(d)

    def stream(self) -> "Stream":
        """Opens a LocalizeStream: send each scan with its odometry pose, and
        the server keeps the road just driven (its window) for you."""
        return Stream(self._native.stream())

    def upload(
        self,
        drive: str,
        keyframes: Iterable[Tuple[int, ObjectSet, np.ndarray]],
        origin: Tuple[float, float],
        batch: int = 50,
    ) -> int:
        """Uploads a drive — (id, objects, 4×4 LiDAR pose in the ENU frame at
        `origin` = (lat, lon)) per keyframe — and ends it (a landmark map
        fuses it then). Needs an operator token. Returns the keyframes sent."""
        rows = [(int(i), s._native, _pose_values(p)) for i, s, p in keyframes]
        return self._native.upload(drive, rows, (float(origin[0]), float(origin[1])), batch=batch)

    def stats(self) -> dict:
        """The server's map totals (map_kind, tiles, landmarks, map_digest, …)."""
        return self._native.stats()
