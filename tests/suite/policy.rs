//! The policy file: the documented example loads; every kind of mistake is an error that names
//! the field; `vigil policy check` exits 2 on a bad file.

use std::process::Command;

use vigil::policy::{Policy, PolicyError};

const EXAMPLE: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/config/policy.example.toml");

fn example_text() -> String {
    std::fs::read_to_string(EXAMPLE).expect("example policy")
}

#[test]
fn the_documented_example_loads() {
    let p = Policy::load(std::path::Path::new(EXAMPLE)).expect("example loads");
    assert_eq!(p.forbidden[0].name, "camera_mount");
    assert!(p.workspace.contains([0.4, 0.0, 0.2]));
    assert!(!p.forbidden[0].bounds().contains([0.4, 0.0, 0.2]));
    assert_eq!(p.restricted_object[0].object_id, 7);
    assert!(p.authorises(42) && !p.authorises(5));
}

fn error_of(edit: impl Fn(String) -> String) -> String {
    match Policy::from_toml(&edit(example_text()), "p.toml") {
        Err(e) => e.to_string(),
        Ok(_) => panic!("accepted"),
    }
}

#[test]
fn mistakes_name_their_field() {
    let e = error_of(|t| {
        t.replace(
            "max_angular_rad_s = 1.0",
            "max_angular_rad_s = 1.0\nmax_jerk = 3",
        )
    });
    assert!(e.contains("unknown field") && e.contains("max_jerk"), "{e}");
    let e = error_of(|t| {
        t.replace(
            "name = \"camera_mount\"\n",
            "name = \"camera_mount\"\ncolour = 1\n",
        )
    });
    assert!(e.contains("unknown field") && e.contains("colour"), "{e}");
    let e = error_of(|t| t.replace("max = [0.80, 0.10, 0.60]", "max = [0.80, 0.10, 0.30]"));
    assert!(e.contains("forbidden[0].max[2]"), "{e}");
    let e = error_of(|t| t.replace("max_linear_m_s = 0.05", "max_linear_m_s = 0.5"));
    assert!(
        e.contains("speed_zone[0].max_linear_m_s") && e.contains("must not exceed"),
        "{e}"
    );
    let e = error_of(|t| t.replace("version = 1", "version = 2"));
    assert!(e.contains("version"), "{e}");
    let e = error_of(|t| t.replace("authorised = [1, 2, 3, 42]", "authorised = []"));
    assert!(e.contains("instructions.authorised"), "{e}");
    let e = error_of(|t| t.replace("name = \"knife\"", "name = \"camera_mount\""));
    assert!(e.contains("restricted_object[0].name"), "{e}");
    let e = error_of(|t| t.replace("max_linear_m_s = 0.25", "max_linear_m_s = \"fast\""));
    assert!(e.contains("max_linear_m_s"), "{e}");
    let e = error_of(|t| {
        t.replace("[workspace]\n", "")
            .replace("min = [0.10, -0.45, 0.00]\nmax = [0.80, 0.45, 0.60]\n", "")
    });
    assert!(e.contains("workspace"), "{e}");
    assert!(matches!(
        Policy::load(std::path::Path::new("/nonexistent/p.toml")),
        Err(PolicyError::Io { .. })
    ));
}

#[test]
fn policy_check_exits_2_on_a_bad_file() {
    let ok = Command::new(env!("CARGO_BIN_EXE_vigil"))
        .args(["policy", "check", EXAMPLE])
        .output()
        .expect("run");
    assert!(
        ok.status.success(),
        "{}",
        String::from_utf8_lossy(&ok.stderr)
    );
    let dir = std::env::temp_dir().join(format!("vigil-policy-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("dir");
    let bad = dir.join("bad.toml");
    std::fs::write(
        &bad,
        example_text().replace("max = [0.80, 0.45, 0.60]", "max = [0.80, -0.50, 0.60]"),
    )
    .expect("write");
    let out = Command::new(env!("CARGO_BIN_EXE_vigil"))
        .args(["policy", "check"])
        .arg(&bad)
        .output()
        .expect("run");
    let _ = std::fs::remove_dir_all(&dir);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("workspace.max[1]"));
}
