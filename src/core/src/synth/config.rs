//! What defines a synthetic domain, and the named domains (presets).

use serde::{Deserialize, Serialize};

/// Relative frequencies of the roof shapes.
#[derive(Clone, Copy, Debug, Serialize, Deserialize, PartialEq)]
pub struct RoofMix {
    /// Flat roofs (with parapet and rooftop structures).
    pub flat: f32,
    /// Two slopes meeting at a ridge along the longer side.
    pub gabled: f32,
    /// Four slopes.
    pub hipped: f32,
}

/// Everything that defines a synthetic domain. Lengths in metres unless said otherwise;
/// ranges are (low, high), sampled uniformly per pair or per object.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(default)]
pub struct SynthConfig {
    /// Image width = height, pixels.
    pub size: usize,
    /// Disparities stay inside [-max_abs_disp, max_abs_disp], pixels.
    pub max_abs_disp: f32,
    /// Ground sampling distance, metres per pixel.
    pub gsd: f32,
    /// Disparity per metre of height, |k| in pixels per metre (the pair's base-to-height
    /// ratio divided by the GSD); the sign is drawn per pair.
    pub parallax_per_metre: (f32, f32),
    /// Street grid spacing (block size incl. street).
    pub block_size: (f32, f32),
    /// Street width.
    pub street_width: (f32, f32),
    /// Largest rotation of the street grid against the image axes, degrees.
    pub grid_angle_deg: f32,
    /// Probability that a lot is built on.
    pub building_density: f32,
    /// Building eave height above the terrain.
    pub building_height: (f32, f32),
    /// Roof shape frequencies.
    pub roof_mix: RoofMix,
    /// Probability that a building is L-shaped.
    pub l_shape_prob: f32,
    /// Expected fraction of the area covered by tree crowns.
    pub tree_density: f32,
    /// Tree height.
    pub tree_height: (f32, f32),
    /// Tree crown radius.
    pub tree_radius: (f32, f32),
    /// Sun azimuth, degrees clockwise from north (image up is north, right is east).
    pub sun_azimuth_deg: f32,
    /// Sun elevation above the horizon, degrees.
    pub sun_elevation_deg: f32,
    /// Wavelength of the coarsest texture octave, pixels.
    pub texture_scale: f32,
    /// Amplitude of the smooth terrain.
    pub terrain_amplitude: f32,
    /// Colour saturation: 1 = natural colours, 0 = grey (panchromatic-looking, 3 equal bands).
    pub saturation: f32,
    /// Gain of the right view against the left.
    pub right_gain: (f32, f32),
    /// Offset of the right view (in [0, 1] intensity units).
    pub right_offset: (f32, f32),
    /// Gamma of the right view.
    pub right_gamma: (f32, f32),
    /// Independent sensor noise of each view (std, [0, 1] units).
    pub noise_std: f32,
}

impl Default for SynthConfig {
    fn default() -> Self {
        domain("city-a").unwrap_or_else(city_a)
    }
}

fn city_a() -> SynthConfig {
    SynthConfig {
        size: 256,
        max_abs_disp: 24.0,
        gsd: 0.5,
        parallax_per_metre: (0.3, 0.7),
        block_size: (45.0, 75.0),
        street_width: (8.0, 14.0),
        grid_angle_deg: 35.0,
        building_density: 0.85,
        building_height: (6.0, 30.0),
        roof_mix: RoofMix {
            flat: 0.5,
            gabled: 0.3,
            hipped: 0.2,
        },
        l_shape_prob: 0.25,
        tree_density: 0.12,
        tree_height: (4.0, 12.0),
        tree_radius: (1.5, 4.0),
        sun_azimuth_deg: 135.0,
        sun_elevation_deg: 60.0,
        texture_scale: 24.0,
        terrain_amplitude: 2.0,
        saturation: 1.0,
        right_gain: (0.9, 1.1),
        right_offset: (-0.03, 0.03),
        right_gamma: (0.9, 1.1),
        noise_std: 0.008,
    }
}

/// Named synthetic domains. "city-a": the default unsupervised training domain, US3D-like
/// (dense mid-rise, colour, sun from the south-east, 0.5 m). "city-b": another sensor, sun and
/// city (sparser and taller buildings, sun from the south-west and lower, stronger radiometric
/// difference between the views, panchromatic-looking, 0.65 m like GaoFen-7). "city-c": held out
/// from every training step, for evaluation on an unseen domain.
pub fn domain(name: &str) -> Option<SynthConfig> {
    match name {
        "city-a" => Some(city_a()),
        "city-b" => Some(SynthConfig {
            gsd: 0.65,
            parallax_per_metre: (0.2, 0.45),
            block_size: (60.0, 110.0),
            street_width: (10.0, 18.0),
            grid_angle_deg: 45.0,
            building_density: 0.5,
            building_height: (12.0, 60.0),
            roof_mix: RoofMix {
                flat: 0.75,
                gabled: 0.1,
                hipped: 0.15,
            },
            l_shape_prob: 0.35,
            tree_density: 0.06,
            tree_height: (5.0, 15.0),
            tree_radius: (2.0, 5.0),
            sun_azimuth_deg: 215.0,
            sun_elevation_deg: 38.0,
            texture_scale: 40.0,
            terrain_amplitude: 4.0,
            saturation: 0.0,
            right_gain: (0.75, 1.3),
            right_offset: (-0.08, 0.08),
            right_gamma: (0.75, 1.35),
            noise_std: 0.015,
            ..city_a()
        }),
        // An evaluation-only domain that no training step sees: low-rise suburbs with trees at
        // WorldView-3's 0.3 m, sun from the south at mid elevation, muted colour.
        "city-c" => Some(SynthConfig {
            gsd: 0.3,
            parallax_per_metre: (0.6, 1.2),
            block_size: (30.0, 55.0),
            street_width: (6.0, 10.0),
            grid_angle_deg: 10.0,
            building_density: 0.7,
            building_height: (3.0, 12.0),
            roof_mix: RoofMix {
                flat: 0.2,
                gabled: 0.5,
                hipped: 0.3,
            },
            l_shape_prob: 0.15,
            tree_density: 0.25,
            tree_height: (3.0, 10.0),
            tree_radius: (1.5, 3.5),
            sun_azimuth_deg: 170.0,
            sun_elevation_deg: 50.0,
            texture_scale: 16.0,
            terrain_amplitude: 3.0,
            saturation: 0.6,
            right_gain: (0.85, 1.2),
            right_offset: (-0.05, 0.05),
            right_gamma: (0.85, 1.2),
            noise_std: 0.01,
            ..city_a()
        }),
        _ => None,
    }
}

/// Names accepted by [`domain`].
pub const DOMAINS: &[&str] = &["city-a", "city-b", "city-c"];
