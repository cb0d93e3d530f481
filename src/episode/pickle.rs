//! A pickle machine that never executes anything.
