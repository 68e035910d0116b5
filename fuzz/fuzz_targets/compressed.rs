#![no_main]
//! `cargo fuzz run compressed`: see docs/fuzzing.md.

#[path = "../../tests/support/fuzz_targets.rs"]
mod targets;

libfuzzer_sys::fuzz_target!(|data: &[u8]| targets::compressed(data));
