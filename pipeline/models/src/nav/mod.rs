//! The navigation policy over frozen frame features (issue 43; DESIGN.md section 5, "Policy on
//! a CPU"): the paper's two encoder roles made CPU-sized and computed once per frame
//! ([`features`], [`structural`]), the trainable part that reads them ([`net`]), its motion
//! primitives ([`vocab`]) and one episode's state ([`session`]).

pub mod controller;
pub mod features;
pub mod mapping;
pub mod net;
pub mod policy;
pub mod scan_match;
pub mod session;
pub mod structural;
pub mod vocab;

pub use features::{FrameFeatures, NavEncoder, NavEncoderConfig};
pub use net::{NavInputs, NavNet, NavNetConfig, NavOutputs};
pub use policy::{NavPolicy, NavPolicyConfig, NavPolicySession};
pub use session::{InputsBuilder, NavDecision, NavSession};
pub use vocab::ActionVocab;

#[cfg(test)]
mod tests;
