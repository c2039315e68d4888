//! Clustering of foreground points into representatives, and segmentation of
//! representatives into person candidates.
//!
//! - [`grid`]: the paper's area-divided mode, one representative per square cell
//!   across all sensors (the default);
//! - [`mean_shift`]: the paper's Table 1 mean shift, as an option;
//! - [`segment`]: representatives grouped into person candidates, guided by the
//!   predicted tracks so that people close together stay apart.

pub mod grid;
pub mod mean_shift;
pub mod segment;

/// One cluster of foreground points: where it is, how many points it stands
/// for, which way the sensors looked at it, and when.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Representative {
    /// Room x, metres.
    pub x: f64,
    /// Room y, metres.
    pub y: f64,
    /// Number of foreground points it stands for.
    pub weight: f64,
    /// Mean unit viewing direction (sensor → point), x; shorter than 1 when
    /// sensors saw the cell from different sides.
    pub ray_x: f64,
    /// Mean unit viewing direction, y.
    pub ray_y: f64,
    /// Bit set of the sensors whose points it holds (sensor index mod 64).
    pub sensors: u64,
}

/// Running sums that become a [`Representative`].
#[derive(Clone, Copy, Debug, Default)]
pub(crate) struct Accumulator {
    pub x: f64,
    pub y: f64,
    pub ray_x: f64,
    pub ray_y: f64,
    pub n: f64,
    pub sensors: u64,
}

impl Accumulator {
    pub fn add(&mut self, x: f64, y: f64, ray_x: f64, ray_y: f64, sensor: usize) {
        self.x += x;
        self.y += y;
        self.ray_x += ray_x;
        self.ray_y += ray_y;
        self.n += 1.0;
        self.sensors |= 1u64 << (sensor % 64);
    }

    pub fn representative(&self) -> Option<Representative> {
        (self.n > 0.0).then(|| Representative {
            x: self.x / self.n,
            y: self.y / self.n,
            weight: self.n,
            ray_x: self.ray_x / self.n,
            ray_y: self.ray_y / self.n,
            sensors: self.sensors,
        })
    }
}
