//! The estimator's options as command-line values, for every command that sets them
//! (`slamd replay mrclam`, `slamd eval random-worlds`): one value enum per option, named in kebab
//! case, and its one conversion into the estimator's own enum. They live here, not on the
//! estimator's enums, because [`crate::slam`] depends on no command-line crate.

use crate::slam::{Initiation, Linearization, UpdateOrder};

/// [`UpdateOrder`] on the command line.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum UpdateOrderArg {
    /// One sighting at a time (the book's Table 10.1).
    Sequential,
    /// A step's sightings in one stacked update.
    Joint,
    /// One sighting at a time, each an iterated EKF update.
    Iterated,
}

/// [`Linearization`] on the command line.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum LinearizationArg {
    /// At the current estimate (the textbook EKF).
    Current,
    /// At each landmark's first estimate (FEJ).
    FirstEstimate,
    /// At the current estimate, projected to see no rotation of the world (OC-EKF).
    ObservabilityConstrained,
}

/// [`Initiation`] on the command line.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum InitiationArg {
    /// Outside the state, in the chapter's provisional list.
    Provisional,
    /// In the state from its first sighting.
    Tentative,
}

impl From<UpdateOrderArg> for UpdateOrder {
    fn from(v: UpdateOrderArg) -> Self {
        match v {
            UpdateOrderArg::Sequential => Self::Sequential,
            UpdateOrderArg::Joint => Self::Joint,
            UpdateOrderArg::Iterated => Self::Iterated,
        }
    }
}

impl From<LinearizationArg> for Linearization {
    fn from(v: LinearizationArg) -> Self {
        match v {
            LinearizationArg::Current => Self::Current,
            LinearizationArg::FirstEstimate => Self::FirstEstimate,
            LinearizationArg::ObservabilityConstrained => Self::ObservabilityConstrained,
        }
    }
}

impl From<InitiationArg> for Initiation {
    fn from(v: InitiationArg) -> Self {
        match v {
            InitiationArg::Provisional => Self::Provisional,
            InitiationArg::Tentative => Self::Tentative,
        }
    }
}
