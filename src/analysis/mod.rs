//! What the screens and figures need from the relevancy core over a whole episode: the readout row of one
//! step, the T x N relevancy timeline per (target, params), modality shares, and a cache.
//!
//! The terminal app and the exports both take their numbers from here, so a figure and a
//! screen never disagree.

mod blank;
mod colour;
mod extra;
pub mod faith;
mod groups;
mod maps;
pub mod palette;
mod readout;
pub mod reduced;
pub mod request;
pub mod sinks;
pub mod stats;
mod step;
pub mod stream;
pub mod study;
mod summary;
mod timeline;
pub mod views;

pub use blank::why_blank;
pub use colour::{ramp_mix, ramp_position};
pub use groups::{modality_shares, token_groups, Shares};
pub use maps::{step_maps, StepMap, StepResult};
pub use readout::{
    chosen_target, main_targets, method_named, methods, query_labels, readout, readout_choices,
    readout_of, readout_words, set_readout, token_labels, Readout,
};
pub use step::{
    block_row, full_matrix, layer_attention, precomputed_rows, read_step, readout_row, step_row,
    streamed_row, streams_steps, STREAM_STEP_VALUES,
};
pub use stream::{map_steps, map_steps_streamed};
pub use summary::{summarise, summarise_target, summarise_with, EpisodeSummary, TargetSummary};
pub use timeline::{
    big_changes, group_columns, normalised, normalised_row, row_changes, timeline, timelines,
    Cache, Normalisation, Timeline,
};

use crate::episode::EpisodeError;
use crate::relevancy::RelevancyError;

/// Why a number could not be computed.
#[derive(Debug, thiserror::Error)]
pub enum AnalysisError {
    /// The file could not be read.
    #[error("{0}")]
    Episode(#[from] EpisodeError),
    /// The episode has no attention (a LIBERO demonstration).
    #[error("{address}: the episode has no attention to explain")]
    NoAttention { address: String },
    /// The core refused the step (NaN in attention, wrong shapes, a result that overflowed).
    #[error("step {step} is invalid: {error}")]
    Step { step: usize, error: RelevancyError },
    /// The file has no faithfulness evaluation.
    #[error("{address}: {}", faith::NO_GROUP)]
    NoFaithfulness { address: String },
    /// A step of a reduced recording with no row: the recorder refused it, or it keeps neither
    /// its full tensors nor the rows asked for.
    #[error("step {step} has no row: {reason}")]
    Refused { step: usize, reason: String },
    /// A reduced recording without full tensors whose reduced rows do not hold the map asked
    /// for (FORMAT.md `steps/reduced`: the extra readouts keep few families).
    #[error("{address}: {no_full}, and its reduced rows do not hold {what} (they hold: {held})")]
    NotHeld {
        address: String,
        what: String,
        /// Which steps asked for keep no full tensors, and which the file keeps
        /// ([`crate::episode::Episode::no_full_words`]).
        no_full: String,
        held: String,
    },
    /// An episode a faithfulness study cannot take.
    #[error("{address}: {reason}")]
    Study { address: String, reason: String },
}
