#![no_main]
//! `cargo fuzz run cdr`: see docs/fuzzing.md.

#[path = "../../tests/support/fuzz_targets.rs"]
mod targets;

libfuzzer_sys::fuzz_target!(|data: &[u8]| targets::cdr(data));
