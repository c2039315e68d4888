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

/// A foreground point as the clustering sees it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ClusterPoint {
    /// Room x, metres (motion-compensated to the frame time).
    pub x: f64,
    /// Room y, metres.
    pub y: f64,
    /// Unit viewing direction (sensor → point), x.
    pub ray_x: f64,
    /// Unit viewing direction, y.
    pub ray_y: f64,
    /// Index of the sensor that measured it.
    pub sensor: usize,
    /// The predicted track that claimed it, if any; clusters never mix claims.
    pub track: Option<usize>,
}

impl ClusterPoint {
    /// An unclaimed point.
    pub fn new(x: f64, y: f64, ray_x: f64, ray_y: f64, sensor: usize) -> Self {
        Self {
            x,
            y,
            ray_x,
            ray_y,
            sensor,
            track: None,
        }
    }
}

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
    /// The predicted track that claimed its points, if any.
    pub track: Option<usize>,
}

/// Running sums that become a [`Representative`].
#[derive(Clone, Copy, Debug, Default)]
pub(crate) struct Accumulator {
    /// Sum of x, metres.
    pub x: f64,
    /// Sum of y, metres.
    pub y: f64,
    /// Sum of ray x.
    pub ray_x: f64,
    /// Sum of ray y.
    pub ray_y: f64,
    /// Number of points.
    pub n: f64,
    /// Bit set of the sensors seen.
    pub sensors: u64,
    /// Track claim of the first point.
    pub track: Option<usize>,
}

impl Accumulator {
    pub fn add(&mut self, p: &ClusterPoint) {
        if self.n == 0.0 {
            self.track = p.track;
        }
        self.x += p.x;
        self.y += p.y;
        self.ray_x += p.ray_x;
        self.ray_y += p.ray_y;
        self.n += 1.0;
        self.sensors |= 1u64 << (p.sensor % 64);
    }

    pub fn representative(&self) -> Option<Representative> {
        (self.n > 0.0).then(|| Representative {
            x: self.x / self.n,
            y: self.y / self.n,
            weight: self.n,
            ray_x: self.ray_x / self.n,
            ray_y: self.ray_y / self.n,
            sensors: self.sensors,
            track: self.track,
        })
    }
}
