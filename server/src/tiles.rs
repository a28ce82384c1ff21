//! The tile key scheme lives in [`objloc_core::geo`] (one definition, shared
//! with the client and the map builder); re-exported here for the server's
//! modules.

pub use objloc_core::geo::{valid_lat_lon, Enu, TileKey, EARTH_RADIUS_M, MAX_LAT_DEG, TILE_KEY_PATTERN, TILE_ZOOM};
