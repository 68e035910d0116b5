//! colcon finds both ROS packages of this repository: `dept3r` (the crate at the root, built by
//! colcon-ros-cargo) and `dept3r_msgs` (msgs/). colcon's recursive crawl stops descending at the
//! first directory it identifies as a package, so msgs/ is found only through the root
//! Cargo.toml's `[workspace.metadata.colcon] additional-packages`, which colcon-cargo reads.
//!
//! Runs `colcon list` (colcon-core and the extensions pinned in tests/requirements.txt) in a
//! workspace whose `src/dept3r` is this repository, as a user clones it. No ROS install and no
//! network; colcon only reads package.xml, Cargo.toml and CMakeLists.txt here.

use std::path::{Path, PathBuf};
use std::process::Command;

fn root() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

/// One line of `colcon list`: name, path relative to the workspace, package type.
#[derive(Debug, PartialEq, Eq)]
struct Listed {
    name: String,
    path: String,
    kind: String,
}

/// `colcon <args>` in `ws`, isolated from the user's colcon configuration: its stdout.
fn colcon(ws: &Path, home: &Path, args: &[&str]) -> String {
    let have = Command::new("python3")
        .args(["-c", "import colcon_core, colcon_ros_cargo, colcon_cargo"])
        .output()
        .is_ok_and(|o| o.status.success());
    assert!(
        have,
        "colcon is required: python3 -m pip install -r tests/requirements.txt"
    );
    let out = Command::new("python3")
        .args([
            "-c",
            "import sys; from colcon_core.command import main; sys.exit(main())",
            "--log-base",
            "/dev/null",
        ])
        .args(args)
        .current_dir(ws)
        .env("COLCON_HOME", home)
        .env_remove("COLCON_DEFAULTS_FILE")
        .output()
        .expect("python3 runs");
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        out.status.success(),
        "colcon {args:?} failed: {}\n{stdout}\n{stderr}",
        out.status
    );
    stdout.into_owned()
}

/// The packages `colcon list` printed, in its order.
fn list(ws: &Path, home: &Path, args: &[&str]) -> Vec<Listed> {
    colcon(ws, home, &[&["list"], args].concat())
        .lines()
        .map(|l| {
            let f: Vec<&str> = l.split('\t').collect();
            assert_eq!(f.len(), 3, "unexpected colcon list line {l:?}");
            Listed {
                name: f[0].to_string(),
                path: f[1].to_string(),
                kind: f[2].trim_matches(['(', ')']).to_string(),
            }
        })
        .collect()
}

fn listed(name: &str, path: &str, kind: &str) -> Listed {
    Listed {
        name: name.into(),
        path: path.into(),
        kind: kind.into(),
    }
}

/// A workspace `ws/src/dept3r` in a temporary directory; `dept3r` is filled by `fill`.
fn workspace(fill: impl FnOnce(&Path)) -> (tempfile::TempDir, PathBuf) {
    let tmp = tempfile::tempdir().unwrap();
    let ws = tmp.path().join("ws");
    std::fs::create_dir_all(ws.join("src")).unwrap();
    std::fs::create_dir_all(tmp.path().join("colcon_home")).unwrap();
    fill(&ws.join("src/dept3r"));
    (tmp, ws)
}

fn require_cargo_ament_build() {
    // Without it colcon-ros-cargo declines the root and colcon-ros lists it as
    // `ros.ament_cargo`, a type no colcon build task builds.
    let have = Command::new("cargo")
        .args(["ament-build", "--help"])
        .output()
        .is_ok_and(|o| o.status.success());
    assert!(
        have,
        "cargo-ament-build is required: cargo install cargo-ament-build --version 0.1.11 --locked"
    );
}

#[test]
fn colcon_lists_the_node_and_its_messages() {
    require_cargo_ament_build();
    // The repository itself (not a copy of some of its files), under src/ as it is cloned.
    let (tmp, ws) = workspace(|dst| std::os::unix::fs::symlink(root(), dst).unwrap());
    let home = tmp.path().join("colcon_home");
    let want = vec![
        listed("dept3r", "src/dept3r", "ament_cargo"),
        listed("dept3r_msgs", "src/dept3r/msgs", "ros.ament_cmake"),
    ];
    assert_eq!(list(&ws, &home, &[]), want);
    // Naming the repository as a base path or as a package path finds both as well.
    assert_eq!(list(&ws, &home, &["--base-paths", "src"]), want);
    let by_path = list(&ws, &home, &["--paths", "src/dept3r"]);
    let names: Vec<&str> = by_path.iter().map(|l| l.name.as_str()).collect();
    assert_eq!(names, ["dept3r", "dept3r_msgs"]);
    // The node's package depends on the messages (tools need them to read ~/tracks), so
    // colcon builds them first.
    let order = colcon(&ws, &home, &["list", "--topological-order", "--names-only"]);
    assert_eq!(order.lines().collect::<Vec<_>>(), ["dept3r_msgs", "dept3r"]);
}

#[test]
fn without_the_workspace_table_colcon_stops_at_the_root() {
    // The control: the same manifests minus `[workspace.metadata.colcon]` hide msgs/, so the
    // table is what makes it visible (and the first test cannot pass by accident).
    require_cargo_ament_build();
    let cargo = std::fs::read_to_string(root().join("Cargo.toml")).unwrap();
    assert!(cargo.contains("[workspace.metadata.colcon]\nadditional-packages = [\"msgs\"]\n"));
    let stripped = cargo.replace(
        "[workspace.metadata.colcon]\nadditional-packages = [\"msgs\"]\n",
        "",
    );
    let (tmp, ws) = workspace(|dst| {
        std::fs::create_dir_all(dst.join("msgs/msg")).unwrap();
        std::fs::write(dst.join("Cargo.toml"), stripped).unwrap();
        for f in ["package.xml", "msgs/package.xml", "msgs/CMakeLists.txt"] {
            std::fs::copy(root().join(f), dst.join(f)).unwrap();
        }
    });
    let home = tmp.path().join("colcon_home");
    assert_eq!(
        list(&ws, &home, &[]),
        vec![listed("dept3r", "src/dept3r", "ament_cargo")]
    );
}
