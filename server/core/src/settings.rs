//! Settings declared once per field, and the one routine that validates them.
//!
//! Each settings type ([`crate::pipeline::Settings`], [`crate::mapping::MapSettings`],
//! [`crate::calibration::CalibrationSettings`]) is a [`declare_settings!`] table: per
//! field its doc (which becomes the OpenAPI description), name, type, default, range
//! and unit. The table generates the struct (serde with defaults and unknown fields
//! refused, the OpenAPI schema), its `Default`, its [`Field`] list and a `validate`
//! that runs [`validate`] here: every field out of its range is reported, each once,
//! then the type's own cross-field rules (written out by hand, they tie fields
//! together) add theirs.

use std::fmt;

/// A setting that is out of range: the field's name and why.
#[derive(Clone, Debug, PartialEq)]
pub struct SettingError {
    /// Name of the offending field (its JSON key).
    pub field: &'static str,
    /// What is wrong with it.
    pub detail: String,
}

impl SettingError {
    /// The field's JSON pointer in a document that holds the settings at `under`
    /// (`""` for a settings document itself, `"/settings"` inside a request).
    pub fn pointer(&self, under: &str) -> String {
        format!("{under}/{}", self.field)
    }
}

/// The values a numeric setting may take.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Bounds {
    /// No numeric range (a choice among names, checked by deserialization).
    Any,
    /// `low ≤ value ≤ high`.
    Closed(f64, f64),
    /// `low < value ≤ high`.
    Above(f64, f64),
}

/// `low ≤ value ≤ high`.
pub const fn closed(low: f64, high: f64) -> Bounds {
    Bounds::Closed(low, high)
}

/// `low < value ≤ high`.
pub const fn above(low: f64, high: f64) -> Bounds {
    Bounds::Above(low, high)
}

impl Bounds {
    /// Whether `value` is finite and within the bounds.
    pub fn contains(&self, value: f64) -> bool {
        match *self {
            Bounds::Any => true,
            Bounds::Closed(low, high) => value.is_finite() && value >= low && value <= high,
            Bounds::Above(low, high) => value.is_finite() && value > low && value <= high,
        }
    }
}

impl fmt::Display for Bounds {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Bounds::Any => f.write_str("any value"),
            Bounds::Closed(low, high) => write!(f, "[{low}, {high}]"),
            Bounds::Above(low, high) => write!(f, "({low}, {high}]"),
        }
    }
}

/// One row of a settings table: what the range check and error messages need.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Field {
    /// The field's name and JSON key.
    pub name: &'static str,
    /// Its unit as printed after a number (`m`, `s`, `°`; empty for counts and ratios).
    pub unit: &'static str,
    /// The values it may take.
    pub bounds: Bounds,
}

/// A setting's value as the range check sees it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Checked {
    /// A real number.
    Real(f64),
    /// A count.
    Integer(u64),
    /// A named choice (an enum); deserialization already refused unknown names.
    Choice,
}

/// How a settings field's type is range-checked.
pub trait SettingValue {
    /// The value as the check sees it.
    fn checked(&self) -> Checked;
}

impl SettingValue for f64 {
    fn checked(&self) -> Checked {
        Checked::Real(*self)
    }
}

impl SettingValue for usize {
    fn checked(&self) -> Checked {
        Checked::Integer(*self as u64)
    }
}

impl SettingValue for u32 {
    fn checked(&self) -> Checked {
        Checked::Integer(u64::from(*self))
    }
}

/// The one validation routine of every settings type: each of `values` (in the
/// order of `fields`) outside its field's bounds is reported once, then
/// `cross_field` adds the problems that tie several fields together. Every
/// problem is returned at once.
pub fn validate(
    fields: &[Field],
    values: &[Checked],
    cross_field: impl FnOnce(&mut Vec<SettingError>),
) -> Result<(), Vec<SettingError>> {
    let mut errors = Vec::new();
    for (field, value) in fields.iter().zip(values) {
        let unit = if field.unit.is_empty() {
            String::new()
        } else {
            format!(" {}", field.unit)
        };
        let detail = match *value {
            Checked::Real(v) if !field.bounds.contains(v) => {
                format!("must be a finite number in {}{unit}, got {v}", field.bounds)
            }
            Checked::Integer(v) if !field.bounds.contains(v as f64) => {
                format!("must be an integer in {}{unit}, got {v}", field.bounds)
            }
            _ => continue,
        };
        errors.push(SettingError {
            field: field.name,
            detail,
        });
    }
    cross_field(&mut errors);
    if errors.is_empty() {
        Ok(())
    } else {
        Err(errors)
    }
}

/// Declares a settings struct as a table, one line per field after its doc:
///
/// ```text
/// /// Doc of the field (the OpenAPI description).
/// name: Type = default, bounds, "unit";
/// ```
///
/// `bounds` is [`closed`]`(low, high)`, [`above`]`(low, high)` or [`Bounds::Any`].
/// After the fields, `cross_field: method;` names a `fn(&self, &mut Vec<SettingError>)`
/// of the type for the rules that tie fields together.
macro_rules! declare_settings {
    (
        $(#[doc = $doc:literal])*
        pub struct $name:ident {
            $(
                $(#[doc = $field_doc:literal])*
                $field:ident : $ty:ty = $default:expr, $bounds:expr, $unit:literal;
            )*
        }
        $(cross_field: $cross:ident;)?
    ) => {
        $(#[doc = $doc])*
        #[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
        #[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
        #[serde(default, deny_unknown_fields)]
        pub struct $name {
            $(
                $(#[doc = $field_doc])*
                pub $field: $ty,
            )*
        }

        impl Default for $name {
            fn default() -> Self {
                Self {
                    $($field: $default,)*
                }
            }
        }

        impl $name {
            /// Every field's name, unit and bounds, in declaration order.
            pub const FIELDS: &'static [$crate::settings::Field] = &[
                $($crate::settings::Field {
                    name: stringify!($field),
                    unit: $unit,
                    bounds: $bounds,
                },)*
            ];

            /// Checks every field; returns all problems at once, each naming its field.
            pub fn validate(&self) -> Result<(), Vec<$crate::settings::SettingError>> {
                let values = [$($crate::settings::SettingValue::checked(&self.$field),)*];
                $crate::settings::validate(Self::FIELDS, &values, |errors| {
                    $(self.$cross(errors);)?
                    let _ = errors;
                })
            }
        }
    };
}

pub(crate) use declare_settings;

#[cfg(test)]
mod tests {
    use super::*;

    /// The pointers of the errors are JSON keys: each table names exactly the
    /// fields serde writes, and its defaults pass its own checks.
    #[test]
    fn every_table_names_its_json_keys_and_its_defaults_are_valid() {
        fn keys<T: serde::Serialize>(value: &T) -> Vec<String> {
            let json = serde_json::to_value(value).unwrap_or_default();
            let mut keys: Vec<String> = json
                .as_object()
                .map(|o| o.keys().cloned().collect())
                .unwrap_or_default();
            keys.sort();
            keys
        }
        fn names(fields: &[Field]) -> Vec<String> {
            let mut names: Vec<String> = fields.iter().map(|f| f.name.to_string()).collect();
            names.sort();
            names
        }
        use crate::calibration::CalibrationSettings;
        use crate::mapping::MapSettings;
        use crate::pipeline::Settings;
        assert_eq!(keys(&Settings::default()), names(Settings::FIELDS));
        assert_eq!(keys(&MapSettings::default()), names(MapSettings::FIELDS));
        assert_eq!(
            keys(&CalibrationSettings::default()),
            names(CalibrationSettings::FIELDS)
        );
        assert_eq!(Settings::default().validate(), Ok(()));
        assert_eq!(MapSettings::default().validate(), Ok(()));
        assert_eq!(CalibrationSettings::default().validate(), Ok(()));
        // fusion_lag_s had two hand-written checks; now one rule, one report.
        for lag in [0.0, -3.0, f64::NAN] {
            let bad = Settings {
                fusion_lag_s: lag,
                ..Settings::default()
            };
            let errors = bad.validate().unwrap_err();
            assert_eq!(errors.len(), 1, "{errors:?}");
            assert_eq!(errors[0].pointer(""), "/fusion_lag_s");
        }
    }

    #[test]
    fn bounds_refuse_non_finite_values_and_an_open_low_end() {
        assert!(closed(0.0, 1.0).contains(0.0));
        assert!(!above(0.0, 1.0).contains(0.0));
        assert!(above(0.0, 1.0).contains(1.0));
        assert!(!closed(0.0, 1.0).contains(f64::NAN));
        assert!(!closed(0.0, f64::INFINITY).contains(f64::INFINITY));
        assert_eq!(above(0.0, 10.0).to_string(), "(0, 10]");
    }

    #[test]
    fn every_bad_field_is_reported_once_with_its_unit_then_the_cross_field_rules() {
        let fields = [
            Field {
                name: "lag_s",
                unit: "s",
                bounds: above(0.0, 10.0),
            },
            Field {
                name: "hits",
                unit: "",
                bounds: closed(1.0, 100.0),
            },
            Field {
                name: "method",
                unit: "",
                bounds: Bounds::Any,
            },
        ];
        let values = [Checked::Real(-3.0), Checked::Integer(0), Checked::Choice];
        let errors = validate(&fields, &values, |e| {
            e.push(SettingError {
                field: "hits",
                detail: "cross".into(),
            })
        })
        .unwrap_err();
        assert_eq!(
            errors,
            vec![
                SettingError {
                    field: "lag_s",
                    detail: "must be a finite number in (0, 10] s, got -3".into()
                },
                SettingError {
                    field: "hits",
                    detail: "must be an integer in [1, 100], got 0".into()
                },
                SettingError {
                    field: "hits",
                    detail: "cross".into()
                },
            ]
        );
        assert_eq!(errors[0].pointer("/settings"), "/settings/lag_s");
        let good = [Checked::Real(0.5), Checked::Integer(4), Checked::Choice];
        assert_eq!(validate(&fields, &good, |_| {}), Ok(()));
    }
}
