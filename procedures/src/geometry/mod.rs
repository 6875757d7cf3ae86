//! Where the table stands and how its frames relate: the site (latitude, heading, gravity, Earth rate) and
//! every frame convention of the project, documented and tested in one place.

pub mod cube;
pub mod frames;
pub mod site;
