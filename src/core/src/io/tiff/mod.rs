//! TIFF, the scene format: whole-image decoding and writing, the streaming window reader, the
//! streaming strip and tile writers, and the GeoTIFF tags they all carry.

pub(crate) mod chunks;
pub(crate) mod color;
pub(crate) mod decode;
pub mod geo;
pub(crate) mod layout;
pub mod strip;
pub mod tile;
pub mod window;
pub mod write;

pub use geo::{read_geo, GeoTags};
pub use layout::SampleType;
pub use strip::StripWriter;
pub use tile::{tiff_tile, TileWriter};
pub use window::{ScanStats, Source, STRIP_LOOKAHEAD};
pub use write::{write_disparity_tiff, write_raster_tiff};
