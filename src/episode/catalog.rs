//! A directory, recursively, as a list of episodes.
