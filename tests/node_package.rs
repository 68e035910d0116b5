//! Issue 5: ROS packaging. Runs `cargo ament-build` (crates.io cargo-ament-build, installed by
//! .ci/run) into a temporary install base and checks the layout `ros2 run` and `ros2 launch`
//! rely on: the ament index marker, `lib/dept3r/dept3r_node` (executable), and share/dept3r/
//! with package.xml, the launch files, the parameters file and the RViz and Foxglove layouts.
//! Also checks package.xml and the parameters file against the node's own declarations. No
//! network.
#![cfg(feature = "ros")]

use std::path::{Path, PathBuf};
use std::process::Command;

fn root() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

/// The target dir this test binary was built in (…/target/debug/deps/<test> → …/target).
fn target_dir() -> PathBuf {
    let bin = PathBuf::from(env!("CARGO_BIN_EXE_dept3r_node"));
    bin.parent().and_then(Path::parent).unwrap().to_path_buf()
}

#[test]
fn cargo_ament_build_layout() {
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
    let have = Command::new(&cargo)
        .args(["ament-build", "--help"])
        .output()
        .is_ok_and(|o| o.status.success());
    assert!(
        have,
        "cargo-ament-build is required: cargo install cargo-ament-build --version 0.1.11 --locked"
    );
    let install = tempfile::tempdir().unwrap();
    let out = Command::new(&cargo)
        .current_dir(root())
        .arg("ament-build")
        .arg("--install-base")
        .arg(install.path())
        .arg("--")
        .arg("--target-dir")
        .arg(target_dir())
        .arg("--locked")
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "cargo ament-build failed: {}\n{}",
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );
    let base = install.path();
    let marker = base.join("share/ament_index/resource_index/packages/dept3r");
    assert!(
        marker.is_file(),
        "no ament index marker {}",
        marker.display()
    );
    let exe = base.join("lib/dept3r/dept3r_node");
    let meta = std::fs::metadata(&exe).unwrap_or_else(|e| panic!("{}: {e}", exe.display()));
    use std::os::unix::fs::PermissionsExt;
    assert!(
        meta.permissions().mode() & 0o111 != 0,
        "dept3r_node is not executable"
    );
    // The installed binary runs and knows its parameters.
    let help = Command::new(&exe).arg("--help").output().unwrap();
    assert!(help.status.success());
    assert!(String::from_utf8_lossy(&help.stdout).contains("window_size"));
    let share = base.join("share/dept3r");
    for f in [
        "package.xml",
        "launch/dept3r.launch.xml",
        "launch/dept3r.launch.py",
        "launch/dept3r.yaml",
        "launch/dept3r.rviz",
        "launch/dept3r.foxglove.json",
    ] {
        assert!(share.join(f).is_file(), "share/dept3r/{f} missing");
    }
}

#[test]
fn package_xml_is_format_3_ament_cargo() {
    let x = std::fs::read_to_string(root().join("package.xml")).unwrap();
    assert!(x.contains("<package format=\"3\">"));
    assert!(x.contains("<name>dept3r</name>"));
    assert!(x.contains("<build_type>ament_cargo</build_type>"));
    let cargo = std::fs::read_to_string(root().join("Cargo.toml")).unwrap();
    let version = cargo
        .lines()
        .find_map(|l| l.strip_prefix("version = \""))
        .and_then(|v| v.strip_suffix('"'))
        .unwrap();
    assert!(
        x.contains(&format!("<version>{version}</version>")),
        "package.xml version != {version}"
    );
}

#[test]
fn launch_parameters_are_the_declared_ones() {
    // Every parameter the node declares appears in launch/dept3r.yaml with a valid value, and
    // the file names nothing else: loading it for the default node must succeed.
    let path = root().join("launch/dept3r.yaml");
    let pairs = dept3r::ros::params::params_from_file(&path, "/dept3r").unwrap();
    let names: std::collections::BTreeSet<String> = pairs.iter().map(|(n, _)| n.clone()).collect();
    for d in dept3r::ros::params::declarations() {
        assert!(
            names.contains(d.name),
            "launch/dept3r.yaml lacks {}",
            d.name
        );
    }
    let ros = dept3r::ros::args::RosArgs {
        params_files: vec![path],
        ..Default::default()
    };
    let v = dept3r::ros::params::initial_values(&ros, "/dept3r").unwrap();
    let defaults: Vec<_> = dept3r::ros::params::declarations()
        .into_iter()
        .map(|d| (d.name.to_string(), d.default))
        .collect();
    for (name, default) in defaults {
        assert_eq!(
            v[&name], default,
            "launch/dept3r.yaml {name} differs from the default"
        );
    }
    for f in ["launch/dept3r.launch.xml", "launch/dept3r.launch.py"] {
        let t = std::fs::read_to_string(root().join(f)).unwrap();
        assert!(
            t.contains("dept3r_node") && t.contains("dept3r.yaml") && t.contains("dept3r.rviz"),
            "{f}"
        );
    }
}
