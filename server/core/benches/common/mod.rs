//! What the simulator benches share.

use lidarspace_core::pipeline::Settings;

/// The pipeline settings of a bench run: the defaults, or the JSON in
/// `LIDARSPACE_SETTINGS` (a tuning aid, e.g. `{"track_gate_m": 0.6}`); exits with
/// status 2 when it does not parse or validate.
pub fn settings_from_env() -> Settings {
    let settings: Settings = match std::env::var("LIDARSPACE_SETTINGS") {
        Ok(json) => match serde_json::from_str(&json) {
            Ok(s) => s,
            Err(e) => {
                eprintln!("LIDARSPACE_SETTINGS: {e}");
                std::process::exit(2);
            }
        },
        Err(_) => Settings::default(),
    };
    if let Err(errors) = settings.validate() {
        eprintln!("invalid settings: {errors:?}");
        std::process::exit(2);
    }
    settings
}
