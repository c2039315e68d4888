//! A zone or counting line as the service stores and serves it: the core
//! definition with its room, version and validity.

use lidarspace_core::zones::ZoneDefinition;
use serde::{Deserialize, Serialize};

/// One version of a zone or counting line of a room.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct Zone {
    /// The definition (its `id` is the zone's, stable across versions).
    #[serde(flatten)]
    pub definition: ZoneDefinition,
    /// The room it belongs to.
    pub room_id: String,
    /// 1 for the definition as created, one more per change.
    pub version: u32,
    /// RFC 3339: since when this version is (or was) current.
    pub valid_from: String,
    /// RFC 3339: when the next version or the deletion replaced it; absent while current.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub valid_to: Option<String>,
}
