//! See the crate docs of `tests/hostile/main.rs`.

#[allow(unused_imports)]
use crate::bin::*;
