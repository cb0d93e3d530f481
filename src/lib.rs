//! attnscope: a terminal inspector for attention in multi-task robot-control transformers.
//!
//! Data flows one way: file -> [`episode`] (lazy source) -> [`relevancy`] core -> [`analysis`]
//! (timelines, cached) -> view -> terminal | PNG/text.
// Errors carry the file, the dataset and both shapes: large, and only on the cold path.
#![allow(clippy::result_large_err)]

pub mod analysis;
pub mod episode;
pub mod export;
pub mod par;
pub mod relevancy;
pub mod report;
pub mod tui;
