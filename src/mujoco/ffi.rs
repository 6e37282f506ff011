//! Raw FFI: bindgen's output for <mujoco/mujoco.h> (2.2.x) plus the guarded shim entry points.
//! Nothing outside `crate::mujoco` uses this module directly.
#![allow(
    non_upper_case_globals,
    non_camel_case_types,
    non_snake_case,
    dead_code,
    unused_imports,
    clippy::all
)]

include!(concat!(env!("OUT_DIR"), "/mujoco_bindings.rs"));

extern "C" {
    pub fn cv_install_handlers();
    pub fn cv_last_error() -> *const std::os::raw::c_char;
    pub fn cv_last_warning() -> *const std::os::raw::c_char;
    pub fn cv_warning_counter() -> std::os::raw::c_int;
    pub fn cv_step(m: *const mjModel, d: *mut mjData) -> std::os::raw::c_int;
    pub fn cv_step1(m: *const mjModel, d: *mut mjData) -> std::os::raw::c_int;
    pub fn cv_step2(m: *const mjModel, d: *mut mjData) -> std::os::raw::c_int;
    pub fn cv_forward(m: *const mjModel, d: *mut mjData) -> std::os::raw::c_int;
    pub fn cv_kinematics(m: *const mjModel, d: *mut mjData) -> std::os::raw::c_int;
    pub fn cv_reset_data(m: *const mjModel, d: *mut mjData) -> std::os::raw::c_int;
    pub fn cv_make_data(m: *const mjModel, out: *mut *mut mjData) -> std::os::raw::c_int;
    pub fn cv_load_xml(
        filename: *const std::os::raw::c_char,
        vfs: *const mjVFS,
        err: *mut std::os::raw::c_char,
        err_sz: std::os::raw::c_int,
        out: *mut *mut mjModel,
    ) -> std::os::raw::c_int;
    pub fn cv_jac_site(
        m: *const mjModel,
        d: *const mjData,
        jacp: *mut mjtNum,
        jacr: *mut mjtNum,
        site: std::os::raw::c_int,
    ) -> std::os::raw::c_int;
    pub fn cv_ray(
        m: *const mjModel,
        d: *const mjData,
        pnt: *const mjtNum,
        vec: *const mjtNum,
        geomgroup: *const mjtByte,
        flg_static: mjtByte,
        bodyexclude: std::os::raw::c_int,
        geomid: *mut std::os::raw::c_int,
        dist: *mut mjtNum,
    ) -> std::os::raw::c_int;
    pub fn cv_contact_force(
        m: *const mjModel,
        d: *const mjData,
        id: std::os::raw::c_int,
        result: *mut mjtNum,
    ) -> std::os::raw::c_int;
    pub fn cv_save_last_xml(
        filename: *const std::os::raw::c_char,
        m: *const mjModel,
        err: *mut std::os::raw::c_char,
        err_sz: std::os::raw::c_int,
        ok: *mut std::os::raw::c_int,
    ) -> std::os::raw::c_int;
}
