//! Build script: bindgen over <mujoco/mujoco.h> (MuJoCo 2.2.x), a small C shim that turns
//! MuJoCo's fatal errors into return codes, and linking against libmujoco.
//! Every failure here ends with one line that says to run `scripts/setup`.

use std::path::{Path, PathBuf};

fn fail(msg: &str) -> ! {
    // One clear line; cargo prints a build script's stderr on failure.
    eprintln!("error: {msg}; run `scripts/setup` to install the system packages checkvla needs");
    std::process::exit(1);
}

fn main() {
    println!("cargo:rerun-if-changed=build.rs");
    println!("cargo:rerun-if-changed=src/mujoco/shim.c");
    println!("cargo:rerun-if-env-changed=MUJOCO_INCLUDE_DIR");
    println!("cargo:rerun-if-env-changed=MUJOCO_LIB_DIR");

    let include_dir = std::env::var("MUJOCO_INCLUDE_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|_| PathBuf::from("/usr/include"));
    let header = include_dir.join("mujoco/mujoco.h");
    let text = std::fs::read_to_string(&header).unwrap_or_else(|_| {
        fail(&format!(
            "MuJoCo header {} not found (package libmujoco-dev)",
            header.display()
        ))
    });
    let version = text
        .lines()
        .find_map(|l| l.trim().strip_prefix("#define mjVERSION_HEADER"))
        .and_then(|v| v.trim().parse::<u32>().ok())
        .unwrap_or_else(|| fail(&format!("no mjVERSION_HEADER in {}", header.display())));
    if !(220..230).contains(&version) {
        fail(&format!(
            "MuJoCo header {} is version {version}, checkvla needs 2.2.x (220-229)",
            header.display()
        ));
    }
    println!("cargo:rustc-env=CHECKVLA_MUJOCO_HEADER_VERSION={version}");

    if let Ok(dir) = std::env::var("MUJOCO_LIB_DIR") {
        println!("cargo:rustc-link-search=native={dir}");
    }
    println!("cargo:rustc-link-lib=dylib=mujoco");

    cc::Build::new()
        .file("src/mujoco/shim.c")
        .include(&include_dir)
        .flag_if_supported("-std=c11")
        .warnings(true)
        .compile("checkvla_mjshim");

    let out = PathBuf::from(std::env::var("OUT_DIR").unwrap()).join("mujoco_bindings.rs");
    generate_bindings(&include_dir, &header, &out);
}

fn generate_bindings(include_dir: &Path, header: &Path, out: &Path) {
    let include = include_dir.to_path_buf();
    let header = header.to_path_buf();
    let result = std::panic::catch_unwind(move || {
        bindgen::Builder::default()
            .header(header.to_string_lossy())
            .clang_arg(format!("-I{}", include.display()))
            .allowlist_function("mj_.*")
            .allowlist_function("mju_.*")
            .allowlist_type("mjt.*")
            .allowlist_type("mjModel")
            .allowlist_type("mjData")
            .allowlist_type("mjVFS")
            .allowlist_type("mjContact")
            .allowlist_var("mj.*")
            .allowlist_var("mju_user_.*")
            .blocklist_function("mjr_.*")
            .blocklist_function("mjui_.*")
            .blocklist_function("mjv_.*")
            .blocklist_type("mjr.*")
            .blocklist_type("mjui.*")
            .blocklist_type("mjUI.*")
            .blocklist_type("mjv.*")
            .rustified_enum("mjtObj_")
            .rustified_enum("mjtWarning_")
            .rustified_enum("mjtGeom_")
            .rustified_enum("mjtJoint_")
            .derive_default(true)
            .layout_tests(false)
            .generate_comments(false)
            .generate()
    });
    match result {
        Ok(Ok(bindings)) => bindings
            .write_to_file(out)
            .unwrap_or_else(|e| fail(&format!("cannot write {}: {e}", out.display()))),
        Ok(Err(e)) => fail(&format!("bindgen could not parse the MuJoCo header: {e}")),
        Err(_) => fail("bindgen failed (libclang missing? package libclang-dev)"),
    }
}
