//! Tests of the default map on synthetic scans.

use super::*;

#[test]
fn settings_defaults_validate_and_bad_values_are_named() {
    assert!(MapSettings::default().validate().is_ok());
    let bad = MapSettings {
        split_distance_m: f64::NAN,
        min_scans: 0,
        ..MapSettings::default()
    };
    let errors = bad.validate().unwrap_err();
    let fields: Vec<_> = errors.iter().map(|e| e.field).collect();
    assert_eq!(fields, vec!["split_distance_m", "min_scans"]);
    let parsed: MapSettings = serde_json::from_str(r#"{"min_points": 5}"#).unwrap();
    assert_eq!(parsed.min_points, 5);
    assert_eq!(parsed.merge_gap_m, MapSettings::default().merge_gap_m);
}
