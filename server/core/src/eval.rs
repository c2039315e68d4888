//! Scoring tracked people against ground truth: mean error, CLEAR-MOT MOTA, IDF1, identity switches.
