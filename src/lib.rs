//! attnscope: a terminal inspector for attention in multi-task robot-control transformers.
//!
//! Data flows one way: file -> [`episode`] (lazy source) -> [`relevancy`] core -> [`analysis`]
//! (timelines, cached) -> view -> terminal | PNG/text.
pub mod analysis;
pub mod episode;
pub mod relevancy;
pub mod tui;
