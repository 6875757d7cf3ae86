//! What runs a procedure on a table while the IMU streams: the links to the table and the IMUs (or the
//! in-process simulator), the safety layer every table command passes, the sequencer and its settle
//! detector, the session that takes a run through its phases (prepare, connect, acquire, conclude), the
//! recorder thread, fixtures of several units, and the resumption of a run cut short from its recording.

pub mod dataset;
pub mod fewer_axes;
pub mod fixture;
pub mod guardian;
pub mod links;
pub mod operator;
pub mod recorder;
pub mod resume;
pub mod safety;
pub mod sequencer;
pub mod session;
pub mod settle;
pub mod sim;
