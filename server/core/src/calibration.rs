//! Sensor poses from a slender rod (the localization paper's section 4.2).
