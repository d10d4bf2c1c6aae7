//! Building blocks of the PorePatch builder: image loading, pore-scale keypoint detection,
//! keypoint anchoring of dense 3D points, and patch extraction.

pub mod anchor;
pub mod detect;
pub mod extract;
pub mod image;
pub mod pipeline;
pub mod psift;
pub mod psift_code;
pub mod record;
pub mod subjects;
pub mod timing;
pub mod units;
pub mod version;
