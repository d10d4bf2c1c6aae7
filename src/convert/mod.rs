//! Converters between PorePatch versions and other patch-dataset layouts.
//!
//! - [`ubc`]: the UBC PhotoTour (Brown) layout read by torchvision's `PhotoTour`, HardNet, HyNet
//!   and SOSNet code: export a version to it, import one (Liberty, Notre Dame, Yosemite) into a
//!   store.

pub mod ubc;
