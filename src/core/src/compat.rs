//! TEMPORARY: the module paths of cbem-core before its restructuring, so that the other crates
//! keep compiling while they move to the new paths. Delete this file (and its two re-exports in
//! `lib.rs` and `io/mod.rs`) once no crate uses `cbem_core::data` or `cbem_core::io::{stream,
//! tiffout}` any more.

/// Old `cbem_core::data`: rasters, datasets, augmentation, synthetic pairs.
pub mod data {
    /// Old `cbem_core::data::raster`.
    pub mod raster {
        pub use crate::contract::INVALID_DISP;
        pub use crate::io::pfm::write_pfm;
        pub use crate::io::png::{write_png_rgb, write_raster_png};
        pub use crate::io::read::{read_disparity, read_raster};
        pub use crate::io::tiff::geo::{read_geo, GeoTags};
        pub use crate::io::tiff::write::{write_disparity_tiff, write_raster_tiff};
        pub use crate::plane::Plane;
        pub use crate::raster::Raster;
        pub use crate::viz::{colorize, turbo, write_gray_png};
    }

    /// Old `cbem_core::data::dataset`.
    pub mod dataset {
        pub use crate::dataset::format::{detect_format, Format};
        pub use crate::dataset::list::list_pairs;
        pub use crate::dataset::pairs::PairPaths;
        pub use crate::dataset::sample::{load_sample, StereoSample};
    }

    /// Old `cbem_core::data::augment`.
    pub mod augment {
        pub use crate::dataset::augment::{center_crop, random_crop, PhotometricAug};
    }

    /// Old `cbem_core::data::synth`.
    pub mod synth {
        pub use crate::synth::config::{domain, RoofMix, SynthConfig, DOMAINS};
        pub use crate::synth::render::{generate_pair, SynthPair};
        pub use crate::synth::writer::write_us3d;
    }

    pub use self::augment::{random_crop, PhotometricAug};
    pub use self::dataset::{
        detect_format, list_pairs, load_sample, Format, PairPaths, StereoSample,
    };
    pub use self::raster::{
        colorize, read_disparity, read_raster, write_disparity_tiff, write_gray_png, write_png_rgb,
        write_raster_png, write_raster_tiff, GeoTags, Plane, Raster, INVALID_DISP,
    };
    pub use self::synth::{domain, generate_pair, write_us3d, SynthConfig, SynthPair};
}

/// Old `cbem_core::io::{stream, tiffout}`.
pub mod io {
    /// Old `cbem_core::io::stream`.
    pub mod stream {
        pub use crate::io::tiff::layout::SampleType;
        pub use crate::io::tiff::strip::StripWriter;
        pub use crate::io::tiff::tile::{tiff_tile, TileWriter};
        pub use crate::io::tiff::window::{ScanStats, Source, STRIP_LOOKAHEAD};
    }

    /// Old `cbem_core::io::tiffout`.
    pub mod tiffout {
        pub use crate::io::tiff::layout::SampleType;
        pub use crate::io::tiff::strip::StripWriter;
        pub use crate::io::tiff::tile::{tiff_tile, TileWriter};
    }
}
