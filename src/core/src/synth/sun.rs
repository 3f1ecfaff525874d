//! The sun: direct light on a sloped surface and cast shadows.

use super::config::SynthConfig;
use super::scene::Scene;

pub(crate) struct Sun {
    /// Unit vector towards the sun in (east, south, up).
    pub(crate) s: [f32; 3],
    /// Horizontal step towards the sun in pixels (x right, y down).
    pub(crate) step: (f32, f32),
    pub(crate) tan_e: f32,
}

impl Sun {
    /// The sun of a domain (elevation clamped to 5..89 degrees).
    pub(crate) fn new(cfg: &SynthConfig) -> Sun {
        let az = cfg.sun_azimuth_deg.to_radians();
        let el = cfg.sun_elevation_deg.clamp(5.0, 89.0).to_radians();
        let (ce, se) = (el.cos(), el.sin());
        Sun {
            s: [ce * az.sin(), -ce * az.cos(), se],
            step: (az.sin(), -az.cos()),
            tan_e: el.tan(),
        }
    }

    /// Direct light for a surface with height gradient (dz/dx, dz/dy) in metres per metre.
    pub(crate) fn direct(&self, gx: f32, gy: f32) -> f32 {
        let inv = 1.0 / (gx * gx + gy * gy + 1.0).sqrt();
        ((-gx * self.s[0] - gy * self.s[1] + self.s[2]) * inv).max(0.0)
    }
}

/// Cast shadows: march from each pixel towards the sun; anything higher than the ray blocks.
pub(crate) fn cast_shadows(scene: &Scene, sun: &Sun, gsd: f32) -> Vec<bool> {
    let (w, h) = (scene.w, scene.h);
    let hmax = scene.height.iter().copied().fold(f32::MIN, f32::max);
    let rise = sun.tan_e * gsd; // metres the ray climbs per pixel
    let mut shadow = vec![false; w * h];
    for y in 0..h {
        for x in 0..w {
            let i = y * w + x;
            let z0 = scene.height[i] + 0.05;
            let steps = ((hmax - z0) / rise).ceil();
            if steps <= 0.0 {
                continue;
            }
            let steps = steps as usize;
            for t in 1..=steps {
                let qx = (x as f32 + t as f32 * sun.step.0).round();
                let qy = (y as f32 + t as f32 * sun.step.1).round();
                if qx < 0.0 || qy < 0.0 || qx >= w as f32 || qy >= h as f32 {
                    break;
                }
                if scene.height[qy as usize * w + qx as usize] > z0 + t as f32 * rise {
                    shadow[i] = true;
                    break;
                }
            }
        }
    }
    shadow
}
