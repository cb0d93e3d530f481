//! The episode format of FORMAT.md, read over a [`super::tree::Tree`].
