//! stub: the drivers helper owns this file
pub mod bridge;
