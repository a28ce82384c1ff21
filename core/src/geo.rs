//! Geodesy of the map: the tile key scheme (the one place it is defined)
//! and local east-north-up frames. Pure arithmetic, shared by the server,
//! the client and the tools that build maps.
//!
//! A tile is a Web-Mercator (slippy-map) tile at zoom [`TILE_ZOOM`] = 17:
//! 305 m × cos(lat) wide, so ~200 m in Karlsruhe (49° N) — a few seconds of
//! driving, a few dozen keyframes. Chosen over S2/H3 because every GIS tool
//! speaks it, its text form is the familiar `z/x/y`, and neighbours are ±1 in
//! x or y. Binary form (sled key prefix, big-endian so that keys sort by tile
//! and a prefix scan visits one tile's keyframes together):
//! `zoom u8 · x u32 BE · y u32 BE` (9 bytes), followed in the store by the
//! keyframe id as u64 BE. Text form for URLs: `17-68645-45215` (also accepted:
//! `17/68645/45215`).
//!
//! Each tile has a local ENU frame (x east, y north, z up, metres) with its
//! origin at the tile centre; keyframe poses are stored in it. The
//! equirectangular mapping used is exact to < 1 mm over a tile.

use std::fmt;

/// Zoom of every tile.
pub const TILE_ZOOM: u8 = 17;
/// WGS84 equatorial radius, metres (the sphere Web Mercator uses).
pub const EARTH_RADIUS_M: f64 = 6_378_137.0;
/// Latitude limit of Web Mercator.
pub const MAX_LAT_DEG: f64 = 85.051_128_78;
/// Largest |height| of a map keyframe, metres from the ellipsoid: every road
/// on Earth lies within ±10 km; twice that leaves room for any datum.
pub const MAX_ABS_HEIGHT_M: f64 = 20_000.0;

/// The text form's grammar as a regular expression (for API schemas):
/// `17`, then `-` or `/`, then x and y as decimal numbers below 2¹⁷ without
/// leading zeros. [`TileKey::parse`] accepts exactly these.
pub const TILE_KEY_PATTERN: &str = "^17[-/](0|[1-9][0-9]{0,4}|1[0-2][0-9]{4}|130[0-9]{3}|1310[0-6][0-9]|13107[01])[-/](0|[1-9][0-9]{0,4}|1[0-2][0-9]{4}|130[0-9]{3}|1310[0-6][0-9]|13107[01])$";

/// A tile of the map.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct TileKey {
    /// Zoom level.
    pub zoom: u8,
    /// Column.
    pub x: u32,
    /// Row (from the north).
    pub y: u32,
}

/// Whether (lat, lon) is a usable WGS84 position.
pub fn valid_lat_lon(lat: f64, lon: f64) -> bool {
    lat.is_finite() && lon.is_finite() && lat.abs() <= MAX_LAT_DEG && lon.abs() <= 180.0
}

fn tiles_per_side(zoom: u8) -> f64 {
    f64::from(1u32 << zoom)
}

impl TileKey {
    /// The tile holding (lat, lon).
    pub fn of(lat: f64, lon: f64) -> TileKey {
        let (fx, fy) = mercator_fraction(lat, lon);
        let n = tiles_per_side(TILE_ZOOM);
        let clamp = |v: f64| (v * n).floor().clamp(0.0, n - 1.0) as u32;
        TileKey { zoom: TILE_ZOOM, x: clamp(fx), y: clamp(fy) }
    }

    /// The 9-byte big-endian binary form.
    pub fn to_bytes(self) -> [u8; 9] {
        let mut b = [0u8; 9];
        b[0] = self.zoom;
        b[1..5].copy_from_slice(&self.x.to_be_bytes());
        b[5..9].copy_from_slice(&self.y.to_be_bytes());
        b
    }

    /// Parses the binary form.
    pub fn from_bytes(b: &[u8]) -> Option<TileKey> {
        if b.len() < 9 {
            return None;
        }
        Some(TileKey {
            zoom: b[0],
            x: u32::from_be_bytes(b[1..5].try_into().ok()?),
            y: u32::from_be_bytes(b[5..9].try_into().ok()?),
        })
    }

    /// Parses `z-x-y` or `z/x/y`.
    ///
    /// # Errors
    /// A message saying what is wrong with the text.
    pub fn parse(text: &str) -> Result<TileKey, String> {
        // Errors quote the text, cut short: a client's megabyte of key must
        // not come back in an error header or message.
        let full = text;
        let text: String = if full.chars().count() > 40 {
            format!("{}…", full.chars().take(40).collect::<String>())
        } else {
            full.to_string()
        };
        let parts: Vec<&str> = full.split(['-', '/']).collect();
        let [z, x, y] = parts[..] else { return Err(format!("tile key '{text}' is not z-x-y")) };
        // Canonical decimal only (no sign, no leading zero): one text per tile.
        let num = |s: &str| {
            let canonical = !s.is_empty() && s.bytes().all(|b| b.is_ascii_digit()) && (s == "0" || !s.starts_with('0'));
            canonical.then(|| s.parse::<u32>().ok()).flatten().ok_or_else(|| {
                let s: String = s.chars().take(12).collect();
                format!("tile key '{text}': '{s}' is not a decimal number")
            })
        };
        let zoom = num(z)?;
        if zoom != u32::from(TILE_ZOOM) {
            return Err(format!("tile key '{text}': zoom {zoom}, this map uses {TILE_ZOOM}"));
        }
        let (x, y) = (num(x)?, num(y)?);
        let n = 1u32 << TILE_ZOOM;
        if x >= n || y >= n {
            return Err(format!("tile key '{text}': x and y must be below {n}"));
        }
        Ok(TileKey { zoom: TILE_ZOOM, x, y })
    }

    /// Centre of the tile = origin of its ENU frame.
    pub fn centre(self) -> (f64, f64) {
        let n = tiles_per_side(self.zoom);
        let lon = (f64::from(self.x) + 0.5) / n * 360.0 - 180.0;
        let merc_y = std::f64::consts::PI * (1.0 - 2.0 * (f64::from(self.y) + 0.5) / n);
        (merc_y.sinh().atan().to_degrees(), lon)
    }

    /// The tile's ENU frame.
    pub fn enu(self) -> Enu {
        let (lat, lon) = self.centre();
        Enu { lat0: lat, lon0: lon }
    }

    /// Every tile that intersects the circle of `radius_m` around (lat, lon).
    pub fn within(lat: f64, lon: f64, radius_m: f64) -> Vec<TileKey> {
        let (a, b) = TileKey::corners(lat, lon, radius_m);
        let mut out = Vec::new();
        for x in a.x..=b.x {
            for y in a.y..=b.y {
                out.push(TileKey { zoom: TILE_ZOOM, x, y });
            }
        }
        out
    }
}

impl TileKey {
    /// How many tiles [`TileKey::within`] would return, without listing
    /// them (a request's search area is checked against a bound first).
    pub fn count_within(lat: f64, lon: f64, radius_m: f64) -> u64 {
        let (a, b) = TileKey::corners(lat, lon, radius_m);
        (u64::from(b.x - a.x) + 1) * (u64::from(b.y - a.y) + 1)
    }

    /// The north-west and south-east tiles of the square around the circle.
    fn corners(lat: f64, lon: f64, radius_m: f64) -> (TileKey, TileKey) {
        let enu = Enu { lat0: lat, lon0: lon };
        let (lat_s, lon_w) = enu.to_geodetic(-radius_m, -radius_m);
        let (lat_n, lon_e) = enu.to_geodetic(radius_m, radius_m);
        (TileKey::of(lat_n, lon_w), TileKey::of(lat_s, lon_e))
    }
}

impl fmt::Display for TileKey {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}-{}-{}", self.zoom, self.x, self.y)
    }
}

fn mercator_fraction(lat: f64, lon: f64) -> (f64, f64) {
    let lat = lat.clamp(-MAX_LAT_DEG, MAX_LAT_DEG).to_radians();
    let fx = (lon + 180.0) / 360.0;
    let fy = (1.0 - (lat.tan() + 1.0 / lat.cos()).ln() / std::f64::consts::PI) / 2.0;
    (fx, fy)
}

/// A local east-north-up frame at (lat0, lon0).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Enu {
    /// Origin latitude, degrees.
    pub lat0: f64,
    /// Origin longitude, degrees.
    pub lon0: f64,
}

impl Enu {
    /// (east, north) metres of (lat, lon).
    pub fn to_enu(&self, lat: f64, lon: f64) -> (f64, f64) {
        let east = (lon - self.lon0).to_radians() * EARTH_RADIUS_M * self.lat0.to_radians().cos();
        let north = (lat - self.lat0).to_radians() * EARTH_RADIUS_M;
        (east, north)
    }

    /// A point of this frame in frame `to` (through WGS84; height unchanged).
    pub fn moved(&self, p: &nalgebra::Point3<f64>, to: &Enu) -> nalgebra::Point3<f64> {
        let (lat, lon) = self.to_geodetic(p.x, p.y);
        let (e, n) = to.to_enu(lat, lon);
        nalgebra::Point3::new(e, n, p.z)
    }

    /// A pose in this frame (`t_this_from_x`) as one in frame `to`: its
    /// position moved, its rotation kept (ENU axes a few km apart agree to
    /// well under a milliradian).
    pub fn moved_pose(&self, t: &crate::object::Pose, to: &Enu) -> crate::object::Pose {
        let p = self.moved(&nalgebra::Point3::from(t.translation.vector), to);
        crate::object::Pose::from_parts(nalgebra::Translation3::from(p.coords), t.rotation)
    }

    /// (lat, lon) of (east, north) metres.
    pub fn to_geodetic(&self, east: f64, north: f64) -> (f64, f64) {
        let lat = self.lat0 + (north / EARTH_RADIUS_M).to_degrees();
        let lon = self.lon0 + (east / (EARTH_RADIUS_M * self.lat0.to_radians().cos())).to_degrees();
        (lat, lon)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn karlsruhe_tiles_are_about_200_m() {
        let k = TileKey::of(49.011, 8.4237);
        let next = TileKey { x: k.x + 1, ..k };
        let (a, b) = (k.centre(), next.centre());
        let (e, _) = Enu { lat0: a.0, lon0: a.1 }.to_enu(b.0, b.1);
        assert!((195.0..210.0).contains(&e), "tile width {e:.1} m");
        assert_eq!(TileKey::of(a.0, a.1), k);
    }

    #[test]
    fn keys_round_trip_and_sort_by_tile() {
        let k = TileKey::of(49.011, 8.4237);
        assert_eq!(TileKey::from_bytes(&k.to_bytes()), Some(k));
        assert_eq!(TileKey::parse(&k.to_string()), Ok(k));
        assert_eq!(TileKey::parse(&format!("17/{}/{}", k.x, k.y)), Ok(k));
        assert!(TileKey::parse("16-1-1").unwrap_err().contains("zoom"));
        assert!(TileKey::parse("17-x-1").is_err());
        let right = TileKey { x: k.x + 1, ..k };
        assert!(k.to_bytes() < right.to_bytes());
        // A huge key is quoted cut short (issue 14: keys echoed into error headers).
        let huge = format!("17-{}-1", "9".repeat(100_000));
        let e = TileKey::parse(&huge).unwrap_err();
        assert!(e.len() < 200, "{} bytes of error", e.len());
        assert!(TileKey::parse(&"x".repeat(100_000)).unwrap_err().len() < 200);
    }

    #[test]
    fn enu_round_trips_and_within_covers_the_circle() {
        let enu = Enu { lat0: 49.0, lon0: 8.4 };
        let (lat, lon) = enu.to_geodetic(120.0, -80.0);
        let (e, n) = enu.to_enu(lat, lon);
        assert!((e - 120.0).abs() < 1e-6 && (n + 80.0).abs() < 1e-6);
        let tiles = TileKey::within(49.011, 8.4237, 150.0);
        assert!((2..=9).contains(&tiles.len()));
        assert!(tiles.contains(&TileKey::of(49.011, 8.4237)));
        for (lat, r) in [(49.011, 150.0), (49.011, 1_000.0), (80.0, 3_500.0), (-33.9, 12.0)] {
            assert_eq!(TileKey::count_within(lat, 8.4237, r), TileKey::within(lat, 8.4237, r).len() as u64);
        }
        // Tiles narrow with latitude: the same circle spans ~30× as many at 80° N.
        assert!(TileKey::count_within(80.0, 8.4, 1_000.0) > 20 * TileKey::count_within(0.0, 8.4, 1_000.0));
        assert!(!valid_lat_lon(f64::NAN, 0.0) && !valid_lat_lon(91.0, 0.0) && valid_lat_lon(49.0, 8.4));
    }
}
