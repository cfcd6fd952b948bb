//! SICK `LMDscandata` codec for the LMS1xx class, CoLa-A (ASCII) and CoLa-B (binary).
//! Field layout: `shared/spec/sick-lmdscandata.md`. Decoding is strict and sequential: every
//! field is read in order and the parse must end exactly at the frame's end.

pub mod telegram;

pub use telegram::*;
