//! Per-episode simulation state (`mjData`): stepping with per-step warning reports, state
//! accessors, Jacobians, contacts, and exact snapshots of the dynamical state.
//! A `Data` is `Send` (move it to a worker thread) but not `Sync`.

use std::sync::Arc;

use super::error::{last_error, MjError};
use super::ffi;
use super::model::{BodyId, GeomId, Model, SiteId};

/// MuJoCo's warning kinds (`mjtWarning`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
pub enum Warning {
    /// (near) singular inertia matrix
    Inertia,
    /// too many contacts for nconmax
    ContactFull,
    /// too many constraints for njmax
    ConstraintFull,
    /// too many visual geoms
    VGeomFull,
    /// bad number in qpos (MuJoCo resets the data)
    BadQpos,
    /// bad number in qvel (MuJoCo resets the data)
    BadQvel,
    /// bad number in qacc (MuJoCo resets the data)
    BadQacc,
    /// bad number in ctrl
    BadCtrl,
}

const WARNINGS: [Warning; 8] = [
    Warning::Inertia,
    Warning::ContactFull,
    Warning::ConstraintFull,
    Warning::VGeomFull,
    Warning::BadQpos,
    Warning::BadQvel,
    Warning::BadQacc,
    Warning::BadCtrl,
];

/// What happened during one call to `step` (or step1/step2/forward).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct StepReport {
    /// warnings MuJoCo raised during the call, with how many times each
    pub warnings: Vec<(Warning, u32)>,
    /// qpos or qvel held a non-finite number after the call
    pub nonfinite: bool,
}

impl StepReport {
    /// True when the simulation can no longer be trusted: bad numbers, a MuJoCo reset after bad
    /// accelerations, or overflowing contact/constraint buffers.
    pub fn is_unstable(&self) -> bool {
        self.nonfinite
            || self.warnings.iter().any(|(w, _)| {
                matches!(
                    w,
                    Warning::BadQpos
                        | Warning::BadQvel
                        | Warning::BadQacc
                        | Warning::BadCtrl
                        | Warning::ContactFull
                        | Warning::ConstraintFull
                )
            })
    }
    fn merge(&mut self, other: StepReport) {
        for (w, n) in other.warnings {
            match self.warnings.iter_mut().find(|(x, _)| *x == w) {
                Some((_, m)) => *m += n,
                None => self.warnings.push((w, n)),
            }
        }
        self.nonfinite |= other.nonfinite;
    }
}

/// One active contact.
#[derive(Clone, Copy, Debug)]
pub struct Contact {
    pub geom1: GeomId,
    pub geom2: GeomId,
    /// signed distance (negative: penetration), m
    pub dist_m: f64,
    pub p_in_world: [f64; 3],
    /// contact frame; the first row is the normal, pointing from geom1 to geom2
    pub frame: [f64; 9],
}

/// The full dynamical state that `mj_step` reads: restoring it and applying the same controls
/// reproduces a trajectory bit for bit. Much smaller than `mj_copyData`'s whole arena.
#[derive(Clone, Debug, PartialEq)]
pub struct Snapshot {
    pub time: f64,
    pub qpos: Vec<f64>,           // (nq)
    pub qvel: Vec<f64>,           // (nv)
    pub act: Vec<f64>,            // (na)
    pub ctrl: Vec<f64>,           // (nu)
    pub qacc_warmstart: Vec<f64>, // (nv)
    pub qfrc_applied: Vec<f64>,   // (nv)
    pub xfrc_applied: Vec<f64>,   // (nbody*6)
    pub mocap_pos: Vec<f64>,      // (nmocap*3)
    pub mocap_quat: Vec<f64>,     // (nmocap*4)
    pub userdata: Vec<f64>,       // (nuserdata)
}

/// Owned simulation data for one model.
pub struct Data {
    ptr: *mut ffi::mjData,
    model: Arc<Model>,
    poisoned: bool,
}

// SAFETY: mjData is plain memory owned by this value; moving it between threads is fine.
// It is not Sync: MuJoCo calls mutate it (even "const" ones use its stack).
unsafe impl Send for Data {}

impl Drop for Data {
    fn drop(&mut self) {
        // SAFETY: ptr came from mj_makeData and is freed once.
        unsafe { ffi::mj_deleteData(self.ptr) };
    }
}

macro_rules! vec_slice {
    ($get:ident, $get_mut:ident, $field:ident, $len:expr, $doc:literal) => {
        #[doc = $doc]
        pub fn $get(&self) -> &[f64] {
            let n = $len(self.model.as_ref());
            // SAFETY: the field holds n mjtNums for this model.
            unsafe { std::slice::from_raw_parts((*self.ptr).$field, n) }
        }
        #[doc = $doc]
        pub fn $get_mut(&mut self) -> &mut [f64] {
            let n = $len(self.model.as_ref());
            // SAFETY: as above; &mut self gives exclusive access.
            unsafe { std::slice::from_raw_parts_mut((*self.ptr).$field, n) }
        }
    };
}

impl Data {
    /// Allocate data for `model`, at the model's default state.
    pub fn new(model: &Arc<Model>) -> Result<Data, MjError> {
        let mut out: *mut ffi::mjData = std::ptr::null_mut();
        // SAFETY: valid model; out receives the data.
        let rc = unsafe { ffi::cv_make_data(model.raw(), &mut out) };
        if rc != 0 || out.is_null() {
            return Err(MjError::Fatal {
                model: model.name().to_string(),
                call: "mj_makeData",
                message: if rc != 0 {
                    last_error()
                } else {
                    "allocation failed".into()
                },
            });
        }
        Ok(Data {
            ptr: out,
            model: Arc::clone(model),
            poisoned: false,
        })
    }

    pub fn model(&self) -> &Arc<Model> {
        &self.model
    }

    fn d(&self) -> &ffi::mjData {
        // SAFETY: ptr is valid for self's lifetime.
        unsafe { &*self.ptr }
    }

    fn warning_counts(&self) -> [i32; 8] {
        let mut out = [0; 8];
        for (i, o) in out.iter_mut().enumerate() {
            *o = self.d().warning[i].number;
        }
        out
    }

    fn guarded(
        &mut self,
        call: &'static str,
        f: unsafe extern "C" fn(*const ffi::mjModel, *mut ffi::mjData) -> i32,
    ) -> Result<StepReport, MjError> {
        if self.poisoned {
            return Err(MjError::Poisoned {
                model: self.model.name().to_string(),
            });
        }
        let before = self.warning_counts();
        // SAFETY: model and data are valid and belong together.
        let rc = unsafe { f(self.model.raw(), self.ptr) };
        if rc != 0 {
            self.poisoned = true;
            return Err(MjError::Fatal {
                model: self.model.name().to_string(),
                call,
                message: last_error(),
            });
        }
        let after = self.warning_counts();
        let warnings = WARNINGS
            .iter()
            .enumerate()
            .filter(|(i, _)| after[*i] > before[*i])
            .map(|(i, w)| (*w, (after[i] - before[i]) as u32))
            .collect();
        let nonfinite = self
            .qpos()
            .iter()
            .chain(self.qvel())
            .any(|x| !x.is_finite());
        Ok(StepReport {
            warnings,
            nonfinite,
        })
    }

    /// One physics step (`mj_step`).
    pub fn step(&mut self) -> Result<StepReport, MjError> {
        self.guarded("mj_step", ffi::cv_step)
    }

    /// `n` physics steps; the report merges all of them. Stops early on instability.
    pub fn step_n(&mut self, n: usize) -> Result<StepReport, MjError> {
        let mut total = StepReport::default();
        for _ in 0..n {
            let r = self.step()?;
            let bad = r.is_unstable();
            total.merge(r);
            if bad {
                break;
            }
        }
        Ok(total)
    }

    /// First half of a step (`mj_step1`): positions and velocities; set controls after it.
    pub fn step1(&mut self) -> Result<StepReport, MjError> {
        self.guarded("mj_step1", ffi::cv_step1)
    }

    /// Second half of a step (`mj_step2`): forces, accelerations, integration.
    pub fn step2(&mut self) -> Result<StepReport, MjError> {
        self.guarded("mj_step2", ffi::cv_step2)
    }

    /// Recompute all derived quantities without integrating (`mj_forward`).
    pub fn forward(&mut self) -> Result<StepReport, MjError> {
        self.guarded("mj_forward", ffi::cv_forward)
    }

    /// Positions-derived quantities only (`mj_kinematics` + `mj_comPos`): body, geom and site
    /// poses, subtree centres of mass and motion dofs, all that `mj_jac*` needs. No
    /// collision, constraints or forces, and the solver warm start is left alone.
    pub fn kinematics(&mut self) -> Result<StepReport, MjError> {
        self.guarded("mj_kinematics", ffi::cv_kinematics)
    }

    /// Back to the model's default state (`mj_resetData`); clears a poisoned state.
    pub fn reset(&mut self) -> Result<(), MjError> {
        // SAFETY: valid pair.
        let rc = unsafe { ffi::cv_reset_data(self.model.raw(), self.ptr) };
        if rc != 0 {
            return Err(MjError::Fatal {
                model: self.model.name().to_string(),
                call: "mj_resetData",
                message: last_error(),
            });
        }
        self.poisoned = false;
        Ok(())
    }

    pub fn time_s(&self) -> f64 {
        self.d().time
    }
    pub fn set_time_s(&mut self, t: f64) {
        unsafe { (*self.ptr).time = t };
    }

    vec_slice!(
        qpos,
        qpos_mut,
        qpos,
        Model::nq,
        "generalized positions (nq)"
    );
    vec_slice!(
        qvel,
        qvel_mut,
        qvel,
        Model::nv,
        "generalized velocities (nv)"
    );
    vec_slice!(act, act_mut, act, Model::na, "actuator activations (na)");
    vec_slice!(ctrl, ctrl_mut, ctrl, Model::nu, "controls (nu)");
    vec_slice!(
        qacc,
        qacc_mut,
        qacc,
        Model::nv,
        "generalized accelerations (nv)"
    );
    vec_slice!(
        qacc_warmstart,
        qacc_warmstart_mut,
        qacc_warmstart,
        Model::nv,
        "solver warm start (nv)"
    );
    vec_slice!(
        qfrc_applied,
        qfrc_applied_mut,
        qfrc_applied,
        Model::nv,
        "applied generalized forces (nv)"
    );
    vec_slice!(
        xfrc_applied,
        xfrc_applied_mut,
        xfrc_applied,
        |m: &Model| m.nbody() * 6,
        "applied Cartesian wrenches, force then torque, world frame (nbody x 6)"
    );
    vec_slice!(
        mocap_pos,
        mocap_pos_mut,
        mocap_pos,
        |m: &Model| m.nmocap() * 3,
        "mocap positions (nmocap x 3)"
    );
    vec_slice!(
        mocap_quat,
        mocap_quat_mut,
        mocap_quat,
        |m: &Model| m.nmocap() * 4,
        "mocap quaternions (nmocap x 4)"
    );
    vec_slice!(
        userdata,
        userdata_mut,
        userdata,
        Model::nuserdata,
        "user data (nuserdata)"
    );
    vec_slice!(
        qfrc_actuator,
        qfrc_actuator_mut,
        qfrc_actuator,
        Model::nv,
        "actuator forces in joint space (nv)"
    );

    fn vec3(p: *const f64, i: usize) -> [f64; 3] {
        // SAFETY: callers pass a field with at least 3*(i+1) entries.
        unsafe { [*p.add(3 * i), *p.add(3 * i + 1), *p.add(3 * i + 2)] }
    }
    fn mat9(p: *const f64, i: usize) -> [f64; 9] {
        let mut out = [0.0; 9];
        // SAFETY: callers pass a field with at least 9*(i+1) entries.
        unsafe { std::ptr::copy_nonoverlapping(p.add(9 * i), out.as_mut_ptr(), 9) };
        out
    }

    /// body frame position in the world frame (after forward/step)
    pub fn xpos(&self, b: BodyId) -> [f64; 3] {
        assert!(b.0 < self.model.nbody());
        Self::vec3(self.d().xpos, b.0)
    }
    /// world_from_body rotation, row-major 3x3
    pub fn xmat(&self, b: BodyId) -> [f64; 9] {
        assert!(b.0 < self.model.nbody());
        Self::mat9(self.d().xmat, b.0)
    }
    /// body orientation quaternion (w, x, y, z)
    pub fn xquat(&self, b: BodyId) -> [f64; 4] {
        assert!(b.0 < self.model.nbody());
        unsafe {
            let p = self.d().xquat.add(4 * b.0);
            [*p, *p.add(1), *p.add(2), *p.add(3)]
        }
    }
    /// body centre of mass in the world frame
    pub fn xipos(&self, b: BodyId) -> [f64; 3] {
        assert!(b.0 < self.model.nbody());
        Self::vec3(self.d().xipos, b.0)
    }
    pub fn site_xpos(&self, s: SiteId) -> [f64; 3] {
        assert!(s.0 < self.model.nsite());
        Self::vec3(self.d().site_xpos, s.0)
    }
    /// world_from_site rotation, row-major 3x3
    pub fn site_xmat(&self, s: SiteId) -> [f64; 9] {
        assert!(s.0 < self.model.nsite());
        Self::mat9(self.d().site_xmat, s.0)
    }
    pub fn geom_xpos(&self, g: GeomId) -> [f64; 3] {
        assert!(g.0 < self.model.ngeom());
        Self::vec3(self.d().geom_xpos, g.0)
    }
    pub fn geom_xmat(&self, g: GeomId) -> [f64; 9] {
        assert!(g.0 < self.model.ngeom());
        Self::mat9(self.d().geom_xmat, g.0)
    }
    /// body velocity (rotational then translational) at the body's com, world-oriented
    pub fn cvel(&self, b: BodyId) -> [f64; 6] {
        assert!(b.0 < self.model.nbody());
        let mut out = [0.0; 6];
        unsafe { std::ptr::copy_nonoverlapping(self.d().cvel.add(6 * b.0), out.as_mut_ptr(), 6) };
        out
    }

    /// number of active contacts
    pub fn ncon(&self) -> usize {
        self.d().ncon as usize
    }

    /// The active contacts.
    pub fn contacts(&self) -> Vec<Contact> {
        (0..self.ncon())
            .map(|i| {
                // SAFETY: i < ncon ≤ nconmax.
                let c = unsafe { &*self.d().contact.add(i) };
                Contact {
                    geom1: GeomId(c.geom1 as usize),
                    geom2: GeomId(c.geom2 as usize),
                    dist_m: c.dist,
                    p_in_world: c.pos,
                    frame: c.frame,
                }
            })
            .collect()
    }

    /// Contact wrench of contact `i` in its contact frame (normal force first).
    pub fn contact_force(&self, i: usize) -> Result<[f64; 6], MjError> {
        if i >= self.ncon() {
            return Err(MjError::Invalid(format!(
                "contact {i} out of range (ncon {})",
                self.ncon()
            )));
        }
        let mut out = [0.0; 6];
        let rc = unsafe {
            ffi::cv_contact_force(self.model.raw(), self.ptr, i as i32, out.as_mut_ptr())
        };
        if rc != 0 {
            return Err(MjError::Fatal {
                model: self.model.name().to_string(),
                call: "mj_contactForce",
                message: last_error(),
            });
        }
        Ok(out)
    }

    /// Translational and rotational Jacobians of a site (each 3 x nv, row-major), written into
    /// the caller's buffers so hot loops do not allocate.
    pub fn jac_site_into(
        &mut self,
        s: SiteId,
        jacp: &mut [f64],
        jacr: &mut [f64],
    ) -> Result<(), MjError> {
        let nv = self.model.nv();
        if s.0 >= self.model.nsite() || jacp.len() != 3 * nv || jacr.len() != 3 * nv {
            return Err(MjError::Invalid(format!(
                "jac_site: site {} of {}, buffers {} and {} (need {})",
                s.0,
                self.model.nsite(),
                jacp.len(),
                jacr.len(),
                3 * nv
            )));
        }
        let rc = unsafe {
            ffi::cv_jac_site(
                self.model.raw(),
                self.ptr,
                jacp.as_mut_ptr(),
                jacr.as_mut_ptr(),
                s.0 as i32,
            )
        };
        if rc != 0 {
            self.poisoned = true;
            return Err(MjError::Fatal {
                model: self.model.name().to_string(),
                call: "mj_jacSite",
                message: last_error(),
            });
        }
        Ok(())
    }

    /// Allocating form of [`Data::jac_site_into`].
    pub fn jac_site(&mut self, s: SiteId) -> Result<(Vec<f64>, Vec<f64>), MjError> {
        let nv = self.model.nv();
        let (mut p, mut r) = (vec![0.0; 3 * nv], vec![0.0; 3 * nv]);
        self.jac_site_into(s, &mut p, &mut r)?;
        Ok((p, r))
    }

    /// Cast a ray from `p_in_world` along `dir_in_world` (need not be unit) against visible
    /// geoms (rgba alpha > 0), skipping `exclude_body`. `geomgroup` masks groups 0..5 (None: all).
    /// Returns (distance in units of |dir|, geom) of the nearest hit.
    pub fn ray(
        &self,
        p_in_world: [f64; 3],
        dir_in_world: [f64; 3],
        exclude_body: Option<BodyId>,
        geomgroup: Option<[u8; 6]>,
        include_static: bool,
    ) -> Option<(f64, GeomId)> {
        let mut geomid = -1i32;
        let mut dist = -1.0;
        let group_ptr = geomgroup.as_ref().map_or(std::ptr::null(), |g| g.as_ptr());
        // SAFETY: valid pair; 3-vectors on the stack; geomgroup null or 6 bytes (mjNGROUP).
        let rc = unsafe {
            ffi::cv_ray(
                self.model.raw(),
                self.ptr,
                p_in_world.as_ptr(),
                dir_in_world.as_ptr(),
                group_ptr,
                u8::from(include_static),
                exclude_body.map_or(-1, |b| b.0 as i32),
                &mut geomid,
                &mut dist,
            )
        };
        if rc != 0 || geomid < 0 || dist < 0.0 {
            None
        } else {
            Some((dist, GeomId(geomid as usize)))
        }
    }

    // ---- snapshots --------------------------------------------------------------------------

    /// Copy the dynamical state.
    pub fn snapshot(&self) -> Snapshot {
        Snapshot {
            time: self.time_s(),
            qpos: self.qpos().to_vec(),
            qvel: self.qvel().to_vec(),
            act: self.act().to_vec(),
            ctrl: self.ctrl().to_vec(),
            qacc_warmstart: self.qacc_warmstart().to_vec(),
            qfrc_applied: self.qfrc_applied().to_vec(),
            xfrc_applied: self.xfrc_applied().to_vec(),
            mocap_pos: self.mocap_pos().to_vec(),
            mocap_quat: self.mocap_quat().to_vec(),
            userdata: self.userdata().to_vec(),
        }
    }

    /// Copy the dynamical state into an existing snapshot (no allocation when sizes match).
    pub fn snapshot_into(&self, s: &mut Snapshot) {
        fn copy(dst: &mut Vec<f64>, src: &[f64]) {
            dst.clear();
            dst.extend_from_slice(src);
        }
        s.time = self.time_s();
        copy(&mut s.qpos, self.qpos());
        copy(&mut s.qvel, self.qvel());
        copy(&mut s.act, self.act());
        copy(&mut s.ctrl, self.ctrl());
        copy(&mut s.qacc_warmstart, self.qacc_warmstart());
        copy(&mut s.qfrc_applied, self.qfrc_applied());
        copy(&mut s.xfrc_applied, self.xfrc_applied());
        copy(&mut s.mocap_pos, self.mocap_pos());
        copy(&mut s.mocap_quat, self.mocap_quat());
        copy(&mut s.userdata, self.userdata());
    }

    /// Restore a snapshot taken from data of the same model, then recompute derived quantities
    /// (`mj_forward`) so accessors such as `xpos` reflect the restored state. Clears poisoning.
    pub fn restore(&mut self, s: &Snapshot) -> Result<(), MjError> {
        let m = Arc::clone(&self.model);
        let checks = [
            ("qpos", s.qpos.len(), m.nq()),
            ("qvel", s.qvel.len(), m.nv()),
            ("act", s.act.len(), m.na()),
            ("ctrl", s.ctrl.len(), m.nu()),
            ("qacc_warmstart", s.qacc_warmstart.len(), m.nv()),
            ("qfrc_applied", s.qfrc_applied.len(), m.nv()),
            ("xfrc_applied", s.xfrc_applied.len(), m.nbody() * 6),
            ("mocap_pos", s.mocap_pos.len(), m.nmocap() * 3),
            ("mocap_quat", s.mocap_quat.len(), m.nmocap() * 4),
            ("userdata", s.userdata.len(), m.nuserdata()),
        ];
        for (what, got, want) in checks {
            if got != want {
                return Err(MjError::SnapshotMismatch {
                    model: m.name().to_string(),
                    what: format!("{what} has {got} entries, model needs {want}"),
                });
            }
        }
        self.poisoned = false;
        self.set_time_s(s.time);
        self.qpos_mut().copy_from_slice(&s.qpos);
        self.qvel_mut().copy_from_slice(&s.qvel);
        self.act_mut().copy_from_slice(&s.act);
        self.ctrl_mut().copy_from_slice(&s.ctrl);
        self.qacc_warmstart_mut().copy_from_slice(&s.qacc_warmstart);
        self.qfrc_applied_mut().copy_from_slice(&s.qfrc_applied);
        self.xfrc_applied_mut().copy_from_slice(&s.xfrc_applied);
        self.mocap_pos_mut().copy_from_slice(&s.mocap_pos);
        self.mocap_quat_mut().copy_from_slice(&s.mocap_quat);
        self.userdata_mut().copy_from_slice(&s.userdata);
        self.forward()?;
        // mj_forward overwrites nothing in the state above except through the warm start
        // used by the next step; restore it again so the next step reads the saved value.
        self.qacc_warmstart_mut().copy_from_slice(&s.qacc_warmstart);
        Ok(())
    }
}
