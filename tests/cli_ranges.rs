//! Out-of-range flags are usage errors naming the value and the allowed range, before any
//! model is loaded or file read (each of these once panicked, aborted or never finished).

use std::process::Command;

/// Runs `dept3r ARGS` and returns (exit code, stderr).
fn dept3r(args: &[&str]) -> (Option<i32>, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_dept3r"))
        .args(args)
        .output()
        .unwrap();
    (
        out.status.code(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

/// Each case: the arguments, then what the message must hold (the value and the range).
#[test]
fn out_of_range_flags_are_rejected_naming_value_and_range() {
    let replay = |extra: &[&'static str]| {
        let mut v = vec!["replay", "in.mcap", "--out", "out.mcap"];
        v.extend_from_slice(extra);
        v
    };
    let cases: Vec<(Vec<&str>, [&str; 2])> = vec![
        (
            replay(&["--window-size", "18446744073709551615"]),
            ["18446744073709551615", "2..=64"],
        ),
        (
            replay(&["--window-size", "100000000000"]),
            ["100000000000", "2..=64"],
        ),
        (replay(&["--stride", "0"]), ["stride 0", "1..=64"]),
        (
            replay(&["--input-width", "14000"]),
            ["14000", "14..=1036, a multiple of 14"],
        ),
        (
            replay(&["--model-input-width", "520"]),
            ["520", "a multiple of 14"],
        ),
        (
            replay(&["--ipc-linger-ms", "18446744073709551615"]),
            ["18446744073709551615", "0..=60000"],
        ),
        (replay(&["--start", "NaN"]), ["NaN", "finite"]),
        (replay(&["--end", "inf"]), ["inf", "finite"]),
        (replay(&["--sync-slop=-1"]), ["-1", "0..=10"]),
        (
            replay(&["--confidence-threshold", "nan"]),
            ["NaN", "finite"],
        ),
        (replay(&["--conf-threshold", "NaN"]), ["\"NaN\"", "finite"]),
        (replay(&["--conf-threshold", "q1.5"]), ["\"q1.5\"", "0..=1"]),
        (
            replay(&["--conf-threshold", "q-0.1"]),
            ["\"q-0.1\"", "0..=1"],
        ),
        (
            replay(&["--conf-threshold", "qnan"]),
            ["\"qnan\"", "finite"],
        ),
        (
            replay(&["--conf-threshold", "abc"]),
            ["\"abc\"", "quantile"],
        ),
        (replay(&["--conf-threshold", ""]), ["\"\"", "empty"]),
        (
            vec!["eval", "--data", "synth:1", "--conf-threshold", "q2"],
            ["\"q2\"", "0..=1"],
        ),
        (replay(&["--track-step", "0"]), ["track step 0", "1..=1036"]),
        (replay(&["--record-limit-mib", "0"]), ["0", "1..=4096"]),
        (
            vec!["synth", "--out", "x", "--frames", "10000"],
            ["10000", "1..=1000"],
        ),
        (
            vec!["synth", "--out", "x", "--size", "100000x10"],
            ["100000", "1..=2048"],
        ),
        (
            vec!["synth", "--out", "x", "--fps", "NaN"],
            ["NaN", "finite"],
        ),
        (
            vec!["eval", "--data", "synth:1", "--frames", "10000"],
            ["10000", "1..=64"],
        ),
        (
            vec!["eval", "--data", "synth:1", "--width", "14000"],
            ["14000", "14..=1036"],
        ),
        (
            vec![
                "eval",
                "--data",
                "synth:1000000000",
                "--predictor",
                "oracle",
            ],
            ["1000000000", "1..=100000"],
        ),
        (
            vec!["eval", "--data", "synth:1", "--oracle-scale", "NaN"],
            ["NaN", "finite"],
        ),
        (
            vec!["bench", "--frames", "100000000000"],
            ["100000000000", "1..=64"],
        ),
        (vec!["bench", "--width", "14000"], ["14000", "14..=1036"]),
        (vec!["bench", "--runs", "0"], ["run count 0", "1..=1000"]),
        (
            vec!["train", "--steps", "1000000000", "--out", "o"],
            ["1000000000", "1..=1000000"],
        ),
        (
            vec![
                "train",
                "--steps",
                "1",
                "--out",
                "o",
                "--eval-frames",
                "1000",
            ],
            ["1000", "1..=64"],
        ),
        (
            vec!["listen", "--deadline-ms", "0"],
            ["deadline (ms) 0", "1..=3600000"],
        ),
        (vec!["listen", "--timeout-s", "NaN"], ["NaN", "finite"]),
    ];
    for (args, wants) in cases {
        let (code, err) = dept3r(&args);
        assert_eq!(code, Some(2), "{args:?} is a usage error: {err}");
        for w in wants {
            assert!(err.contains(w), "{args:?}: {w:?} not in {err}");
        }
    }
}

#[test]
fn in_range_values_still_parse() {
    // Reaches the bag, which does not exist: the flags were accepted.
    let (code, err) = dept3r(&[
        "replay",
        "no-such.mcap",
        "--out",
        "out.mcap",
        "--window-size",
        "64",
        "--input-width",
        "1036",
        "--start",
        "0.5",
        "--sync-slop",
        "10",
        "--ipc-linger-ms",
        "60000",
        "--conf-threshold",
        "q0.25",
    ]);
    assert_eq!(code, Some(1), "{err}");
    assert!(err.contains("no-such.mcap"), "{err}");
}

#[test]
fn help_documents_the_ranges() {
    let out = Command::new(env!("CARGO_BIN_EXE_dept3r"))
        .args(["replay", "--help"])
        .output()
        .unwrap();
    let help = String::from_utf8_lossy(&out.stdout);
    for w in ["2..=64", "14..=1036", "0..=60000"] {
        assert!(help.contains(w), "{w} not in replay --help");
    }
}
