//! What people read: the tables of a calibration and a verification, the progress of a running run and its
//! events, the calibration certificate, the figures, and the files other tools load (`formats`).

pub mod certificate;
pub mod formats;
pub mod plot;
pub mod progress;
pub mod report;
