//! Figures (SVG or PNG) from plain data: ADEV curves, fit residuals, Kalman estimates, PSDs.
// (being written)
#![allow(dead_code)]
