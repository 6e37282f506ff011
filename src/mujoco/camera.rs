//! A pinhole camera built on `mj_ray` (no OpenGL): depth images and point visibility with
//! occlusion. Convention (MuJoCo's): the camera looks along the mount site's −z axis, +y is up,
//! +x is right; pixel (0, 0) is the top-left corner. Depth is z-depth along the optical axis, m.

use super::data::Data;
use super::model::{BodyId, GeomId, SiteId};

/// Pinhole intrinsics.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Intrinsics {
    pub width_px: usize,
    pub height_px: usize,
    /// vertical field of view, radians
    pub fovy_rad: f64,
    /// rays that hit nothing within this range report it, m
    pub max_range_m: f64,
}

impl Intrinsics {
    /// focal length in pixels
    pub fn focal_px(&self) -> f64 {
        0.5 * self.height_px as f64 / (0.5 * self.fovy_rad).tan()
    }
}

/// A ray-cast camera mounted on a site.
#[derive(Clone, Debug)]
pub struct RayCamera {
    pub site: SiteId,
    pub intrinsics: Intrinsics,
    /// body whose geoms the camera never sees (its own housing), if any
    pub exclude_body: Option<BodyId>,
    /// geom groups the camera sees (MuJoCo's 6 groups); None sees all
    pub geomgroup: Option<[u8; 6]>,
}

/// A point's projection into the image.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Projection {
    pub u_px: f64,
    pub v_px: f64,
    pub depth_m: f64,
}

impl RayCamera {
    pub fn new(site: SiteId, intrinsics: Intrinsics) -> RayCamera {
        RayCamera {
            site,
            intrinsics,
            exclude_body: None,
            geomgroup: None,
        }
    }

    /// Camera origin and world_from_camera axes (x right, y up, z backwards) from the site.
    pub fn pose(&self, data: &Data) -> ([f64; 3], [[f64; 3]; 3]) {
        let p = data.site_xpos(self.site);
        let r = data.site_xmat(self.site); // row-major world_from_site
        let col = |j: usize| [r[j], r[3 + j], r[6 + j]];
        (p, [col(0), col(1), col(2)])
    }

    /// Project a world point; None when behind the camera or outside the image.
    pub fn project(&self, data: &Data, p_in_world: [f64; 3]) -> Option<Projection> {
        let (c, axes) = self.pose(data);
        let d = [
            p_in_world[0] - c[0],
            p_in_world[1] - c[1],
            p_in_world[2] - c[2],
        ];
        let dot = |a: [f64; 3]| a[0] * d[0] + a[1] * d[1] + a[2] * d[2];
        let (x, y, z) = (dot(axes[0]), dot(axes[1]), dot(axes[2]));
        let depth = -z;
        if depth <= 1e-9 {
            return None;
        }
        let f = self.intrinsics.focal_px();
        let (w, h) = (
            self.intrinsics.width_px as f64,
            self.intrinsics.height_px as f64,
        );
        let u = w / 2.0 + f * x / depth;
        let v = h / 2.0 - f * y / depth;
        if u < 0.0 || u >= w || v < 0.0 || v >= h {
            return None;
        }
        Some(Projection {
            u_px: u,
            v_px: v,
            depth_m: depth,
        })
    }

    /// Cast the ray through pixel centre (u, v); returns (z-depth, geom hit).
    pub fn cast_pixel(&self, data: &Data, u: usize, v: usize) -> Option<(f64, GeomId)> {
        let (c, axes) = self.pose(data);
        let f = self.intrinsics.focal_px();
        let x = (u as f64 + 0.5 - self.intrinsics.width_px as f64 / 2.0) / f;
        let y = -(v as f64 + 0.5 - self.intrinsics.height_px as f64 / 2.0) / f;
        // direction with unit optical-axis component: mj_ray's distance is then the z-depth
        let dir = [
            axes[0][0] * x + axes[1][0] * y - axes[2][0],
            axes[0][1] * x + axes[1][1] * y - axes[2][1],
            axes[0][2] * x + axes[1][2] * y - axes[2][2],
        ];
        data.ray(c, dir, self.exclude_body, self.geomgroup, true)
            .filter(|(dist, _)| *dist <= self.intrinsics.max_range_m)
    }

    /// Depth image, row-major (height x width), z-depth in m; `max_range_m` where nothing is hit.
    pub fn depth_image(&self, data: &Data) -> Vec<f32> {
        let Intrinsics {
            width_px,
            height_px,
            max_range_m,
            ..
        } = self.intrinsics;
        let mut out = Vec::with_capacity(width_px * height_px);
        for v in 0..height_px {
            for u in 0..width_px {
                let d = self.cast_pixel(data, u, v).map_or(max_range_m, |(d, _)| d);
                out.push(d as f32);
            }
        }
        out
    }

    /// Is `p_in_world` in view and unoccluded? A ray from the camera to the point must reach
    /// it (within `tol_m`) or first hit a geom of `target_body` (the point's own body).
    pub fn visible(
        &self,
        data: &Data,
        p_in_world: [f64; 3],
        target_body: Option<BodyId>,
        tol_m: f64,
    ) -> bool {
        if self.project(data, p_in_world).is_none() {
            return false;
        }
        let (c, _) = self.pose(data);
        let d = [
            p_in_world[0] - c[0],
            p_in_world[1] - c[1],
            p_in_world[2] - c[2],
        ];
        let dist = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
        if dist > self.intrinsics.max_range_m {
            return false;
        }
        let unit = [d[0] / dist, d[1] / dist, d[2] / dist];
        match data.ray(c, unit, self.exclude_body, self.geomgroup, true) {
            None => true,
            Some((hit, g)) => {
                hit >= dist - tol_m || target_body.is_some_and(|b| data.model().geom_body(g) == b)
            }
        }
    }
}
