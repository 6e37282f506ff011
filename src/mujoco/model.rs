//! A compiled MuJoCo model (`mjModel`), loaded from an MJCF file or string, with typed ids.
//! A `Model` is immutable after loading and shared across threads; it owns no simulation state.

use std::ffi::{CStr, CString};
use std::os::raw::c_char;
use std::path::Path;

use super::error::{closest, install_handlers, last_error, MjError};
use super::ffi;

/// The kinds of named model elements that can be looked up.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ObjKind {
    Body,
    Joint,
    Geom,
    Site,
    Actuator,
}

impl ObjKind {
    fn label(self) -> &'static str {
        match self {
            ObjKind::Body => "body",
            ObjKind::Joint => "joint",
            ObjKind::Geom => "geom",
            ObjKind::Site => "site",
            ObjKind::Actuator => "actuator",
        }
    }
    fn mjt(self) -> ffi::mjtObj {
        match self {
            ObjKind::Body => ffi::mjtObj::mjOBJ_BODY,
            ObjKind::Joint => ffi::mjtObj::mjOBJ_JOINT,
            ObjKind::Geom => ffi::mjtObj::mjOBJ_GEOM,
            ObjKind::Site => ffi::mjtObj::mjOBJ_SITE,
            ObjKind::Actuator => ffi::mjtObj::mjOBJ_ACTUATOR,
        }
    }
}

macro_rules! typed_id {
    ($name:ident, $doc:literal) => {
        #[doc = $doc]
        #[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
        pub struct $name(pub usize);
        impl $name {
            pub fn index(self) -> usize {
                self.0
            }
        }
    };
}
typed_id!(BodyId, "Index of a body (`mjOBJ_BODY`).");
typed_id!(JointId, "Index of a joint (`mjOBJ_JOINT`).");
typed_id!(GeomId, "Index of a geom (`mjOBJ_GEOM`).");
typed_id!(SiteId, "Index of a site (`mjOBJ_SITE`).");
typed_id!(ActuatorId, "Index of an actuator (`mjOBJ_ACTUATOR`).");

/// Joint types (`mjtJoint`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum JointKind {
    Free,
    Ball,
    Slide,
    Hinge,
}

/// An owned, compiled model. `Send + Sync`: MuJoCo never writes to `mjModel` during simulation.
pub struct Model {
    ptr: *mut ffi::mjModel,
    name: String,
}

// SAFETY: the model is read-only after compilation; MuJoCo's step functions take it by const
// pointer. All mutation goes through `&mut self`.
unsafe impl Send for Model {}
unsafe impl Sync for Model {}

impl Drop for Model {
    fn drop(&mut self) {
        // SAFETY: ptr came from mj_loadXML and is freed once.
        unsafe { ffi::mj_deleteModel(self.ptr) };
    }
}

const VFS_FILE: &str = "model.xml";

impl Model {
    /// Load and compile an MJCF file. Relative includes resolve against the file's folder.
    pub fn from_file(path: &Path) -> Result<Model, MjError> {
        install_handlers();
        let name = path.display().to_string();
        if !path.exists() {
            return Err(MjError::Load {
                model: name,
                message: "file not found".into(),
            });
        }
        let cpath = CString::new(path.to_string_lossy().as_bytes())
            .map_err(|_| MjError::Invalid("path contains a NUL byte".into()))?;
        Self::load(name, &cpath, std::ptr::null())
    }

    /// Compile an MJCF document held in memory (through MuJoCo's virtual file system).
    /// `name` identifies the model in error messages.
    pub fn from_xml_str(name: &str, xml: &str) -> Result<Model, MjError> {
        install_handlers();
        let vfs = Vfs::new()?;
        vfs.add(VFS_FILE, xml.as_bytes())?;
        let fname = CString::new(VFS_FILE).unwrap();
        Self::load(name.to_string(), &fname, vfs.ptr)
    }

    fn load(name: String, file: &CStr, vfs: *const ffi::mjVFS) -> Result<Model, MjError> {
        let mut err = vec![0 as c_char; 1024];
        let mut out: *mut ffi::mjModel = std::ptr::null_mut();
        // SAFETY: err has the size we pass; vfs is null or a live VFS; out receives the model.
        let rc = unsafe {
            ffi::cv_load_xml(
                file.as_ptr(),
                vfs,
                err.as_mut_ptr(),
                err.len() as i32,
                &mut out,
            )
        };
        if rc != 0 {
            return Err(MjError::Fatal {
                model: name,
                call: "mj_loadXML",
                message: last_error(),
            });
        }
        if out.is_null() {
            // SAFETY: MuJoCo NUL-terminates the error buffer.
            let message = unsafe { CStr::from_ptr(err.as_ptr()) }
                .to_string_lossy()
                .trim()
                .to_string();
            return Err(MjError::Load {
                model: name,
                message,
            });
        }
        Ok(Model { ptr: out, name })
    }

    /// Name used in error messages.
    pub fn name(&self) -> &str {
        &self.name
    }

    pub(crate) fn raw(&self) -> *const ffi::mjModel {
        self.ptr
    }

    pub(crate) fn m(&self) -> &ffi::mjModel {
        // SAFETY: ptr is valid for the model's lifetime.
        unsafe { &*self.ptr }
    }

    /// Mutable physics options (timestep, integrator, ...). Only before creating `Data`.
    pub fn set_timestep(&mut self, timestep_s: f64) {
        // SAFETY: exclusive access through &mut self.
        unsafe { (*self.ptr).opt.timestep = timestep_s };
    }

    pub fn timestep_s(&self) -> f64 {
        self.m().opt.timestep
    }
    /// number of generalized coordinates
    pub fn nq(&self) -> usize {
        self.m().nq as usize
    }
    /// number of degrees of freedom
    pub fn nv(&self) -> usize {
        self.m().nv as usize
    }
    /// number of actuators / controls
    pub fn nu(&self) -> usize {
        self.m().nu as usize
    }
    /// number of activation states
    pub fn na(&self) -> usize {
        self.m().na as usize
    }
    pub fn nbody(&self) -> usize {
        self.m().nbody as usize
    }
    pub fn njnt(&self) -> usize {
        self.m().njnt as usize
    }
    pub fn ngeom(&self) -> usize {
        self.m().ngeom as usize
    }
    pub fn nsite(&self) -> usize {
        self.m().nsite as usize
    }
    pub fn nmocap(&self) -> usize {
        self.m().nmocap as usize
    }
    pub fn nuserdata(&self) -> usize {
        self.m().nuserdata as usize
    }
    /// rows available in the constraint Jacobian
    pub fn njmax(&self) -> usize {
        self.m().njmax as usize
    }
    /// contacts available in the contact list
    pub fn nconmax(&self) -> usize {
        self.m().nconmax as usize
    }

    fn count(&self, kind: ObjKind) -> usize {
        match kind {
            ObjKind::Body => self.nbody(),
            ObjKind::Joint => self.njnt(),
            ObjKind::Geom => self.ngeom(),
            ObjKind::Site => self.nsite(),
            ObjKind::Actuator => self.nu(),
        }
    }

    /// The name of element `index` of `kind` ("" when unnamed).
    pub fn name_of(&self, kind: ObjKind, index: usize) -> &str {
        let m = self.m();
        let adr_ptr = match kind {
            ObjKind::Body => m.name_bodyadr,
            ObjKind::Joint => m.name_jntadr,
            ObjKind::Geom => m.name_geomadr,
            ObjKind::Site => m.name_siteadr,
            ObjKind::Actuator => m.name_actuatoradr,
        };
        assert!(
            index < self.count(kind),
            "{} index {index} out of range",
            kind.label()
        );
        // SAFETY: index < count; names is a NUL-separated buffer of nnames chars.
        unsafe {
            let adr = *adr_ptr.add(index) as usize;
            CStr::from_ptr(m.names.add(adr)).to_str().unwrap_or("")
        }
    }

    /// All names of `kind`, in index order.
    pub fn names(&self, kind: ObjKind) -> Vec<&str> {
        (0..self.count(kind))
            .map(|i| self.name_of(kind, i))
            .collect()
    }

    fn lookup(&self, kind: ObjKind, name: &str) -> Result<usize, MjError> {
        let cname =
            CString::new(name).map_err(|_| MjError::Invalid("name contains a NUL byte".into()))?;
        // SAFETY: valid model and NUL-terminated name.
        let id = unsafe { ffi::mj_name2id(self.ptr, kind.mjt() as i32, cname.as_ptr()) };
        if id >= 0 {
            Ok(id as usize)
        } else {
            Err(MjError::UnknownName {
                model: self.name.clone(),
                kind: kind.label(),
                name: name.to_string(),
                suggestions: closest(name, self.names(kind).into_iter()),
            })
        }
    }

    pub fn body(&self, name: &str) -> Result<BodyId, MjError> {
        self.lookup(ObjKind::Body, name).map(BodyId)
    }
    pub fn joint(&self, name: &str) -> Result<JointId, MjError> {
        self.lookup(ObjKind::Joint, name).map(JointId)
    }
    pub fn geom(&self, name: &str) -> Result<GeomId, MjError> {
        self.lookup(ObjKind::Geom, name).map(GeomId)
    }
    pub fn site(&self, name: &str) -> Result<SiteId, MjError> {
        self.lookup(ObjKind::Site, name).map(SiteId)
    }
    pub fn actuator(&self, name: &str) -> Result<ActuatorId, MjError> {
        self.lookup(ObjKind::Actuator, name).map(ActuatorId)
    }

    // ---- per-element properties -------------------------------------------------------------

    pub fn jnt_kind(&self, j: JointId) -> JointKind {
        // SAFETY: j came from this model (index < njnt).
        match unsafe { *self.m().jnt_type.add(j.0) } {
            0 => JointKind::Free,
            1 => JointKind::Ball,
            2 => JointKind::Slide,
            _ => JointKind::Hinge,
        }
    }
    /// start address of the joint's coordinates in qpos
    pub fn jnt_qposadr(&self, j: JointId) -> usize {
        unsafe { *self.m().jnt_qposadr.add(j.0) as usize }
    }
    /// start address of the joint's degrees of freedom in qvel
    pub fn jnt_dofadr(&self, j: JointId) -> usize {
        unsafe { *self.m().jnt_dofadr.add(j.0) as usize }
    }
    /// joint limits (lo, hi), or None when the joint is unlimited
    pub fn jnt_range(&self, j: JointId) -> Option<(f64, f64)> {
        let m = self.m();
        unsafe {
            if *m.jnt_limited.add(j.0) == 0 {
                None
            } else {
                Some((*m.jnt_range.add(2 * j.0), *m.jnt_range.add(2 * j.0 + 1)))
            }
        }
    }
    /// body a joint belongs to
    pub fn jnt_body(&self, j: JointId) -> BodyId {
        unsafe { BodyId(*self.m().jnt_bodyid.add(j.0) as usize) }
    }
    pub fn body_parent(&self, b: BodyId) -> BodyId {
        unsafe { BodyId(*self.m().body_parentid.add(b.0) as usize) }
    }
    /// top-level ancestor below the world body
    pub fn body_root(&self, b: BodyId) -> BodyId {
        unsafe { BodyId(*self.m().body_rootid.add(b.0) as usize) }
    }
    pub fn body_mass(&self, b: BodyId) -> f64 {
        unsafe { *self.m().body_mass.add(b.0) }
    }
    pub fn geom_body(&self, g: GeomId) -> BodyId {
        unsafe { BodyId(*self.m().geom_bodyid.add(g.0) as usize) }
    }
    /// geom size parameters (meaning depends on the geom type)
    pub fn geom_size(&self, g: GeomId) -> [f64; 3] {
        unsafe {
            let p = self.m().geom_size.add(3 * g.0);
            [*p, *p.add(1), *p.add(2)]
        }
    }
    /// geom type as MuJoCo's mjtGeom integer (2 sphere, 3 capsule, 5 cylinder, 6 box, ...)
    pub fn geom_type(&self, g: GeomId) -> i32 {
        unsafe { *self.m().geom_type.add(g.0) }
    }
    pub fn geom_rgba(&self, g: GeomId) -> [f32; 4] {
        unsafe {
            let p = self.m().geom_rgba.add(4 * g.0);
            [*p, *p.add(1), *p.add(2), *p.add(3)]
        }
    }
    /// geom position in its body's frame
    pub fn geom_pos(&self, g: GeomId) -> [f64; 3] {
        unsafe {
            let p = self.m().geom_pos.add(3 * g.0);
            [*p, *p.add(1), *p.add(2)]
        }
    }
    /// geom orientation in its body's frame (w, x, y, z)
    pub fn geom_quat(&self, g: GeomId) -> [f64; 4] {
        unsafe {
            let p = self.m().geom_quat.add(4 * g.0);
            [*p, *p.add(1), *p.add(2), *p.add(3)]
        }
    }
    /// visibility group of a geom (0..5)
    pub fn geom_group(&self, g: GeomId) -> i32 {
        unsafe { *self.m().geom_group.add(g.0) }
    }
    /// the body this body is welded to (the world body 0 for static fixtures)
    pub fn body_weld(&self, b: BodyId) -> BodyId {
        unsafe { BodyId(*self.m().body_weldid.add(b.0) as usize) }
    }
    pub fn site_body(&self, s: SiteId) -> BodyId {
        unsafe { BodyId(*self.m().site_bodyid.add(s.0) as usize) }
    }
    /// actuator control range (lo, hi), or None when unlimited
    pub fn actuator_ctrlrange(&self, a: ActuatorId) -> Option<(f64, f64)> {
        let m = self.m();
        unsafe {
            if *m.actuator_ctrllimited.add(a.0) == 0 {
                None
            } else {
                Some((
                    *m.actuator_ctrlrange.add(2 * a.0),
                    *m.actuator_ctrlrange.add(2 * a.0 + 1),
                ))
            }
        }
    }
    /// default joint positions of the model (qpos0)
    pub fn qpos0(&self) -> &[f64] {
        unsafe { std::slice::from_raw_parts(self.m().qpos0, self.nq()) }
    }

    /// Write the compiled model back as MJCF (MuJoCo's `mj_saveLastXML`).
    pub fn save_xml(&self, path: &Path) -> Result<(), MjError> {
        let cpath = CString::new(path.to_string_lossy().as_bytes())
            .map_err(|_| MjError::Invalid("path contains a NUL byte".into()))?;
        let mut err = vec![0 as c_char; 1024];
        let mut ok = 0;
        let rc = unsafe {
            ffi::cv_save_last_xml(cpath.as_ptr(), self.ptr, err.as_mut_ptr(), 1024, &mut ok)
        };
        if rc != 0 {
            return Err(MjError::Fatal {
                model: self.name.clone(),
                call: "mj_saveLastXML",
                message: last_error(),
            });
        }
        if ok == 0 {
            let message = unsafe { CStr::from_ptr(err.as_ptr()) }
                .to_string_lossy()
                .to_string();
            return Err(MjError::Invalid(format!(
                "could not save {}: {message}",
                path.display()
            )));
        }
        Ok(())
    }
}

/// A heap-allocated virtual file system (mjVFS is ~2 MB: never on the stack).
struct Vfs {
    ptr: *mut ffi::mjVFS,
}

impl Vfs {
    fn new() -> Result<Vfs, MjError> {
        let layout = std::alloc::Layout::new::<ffi::mjVFS>();
        // SAFETY: non-zero-sized layout; zeroed memory is a valid (empty) mjVFS, then defaulted.
        let ptr = unsafe { std::alloc::alloc_zeroed(layout) as *mut ffi::mjVFS };
        if ptr.is_null() {
            return Err(MjError::Invalid(
                "out of memory allocating the MuJoCo VFS".into(),
            ));
        }
        unsafe { ffi::mj_defaultVFS(ptr) };
        Ok(Vfs { ptr })
    }

    fn add(&self, filename: &str, bytes: &[u8]) -> Result<(), MjError> {
        let cname = CString::new(filename).unwrap();
        // SAFETY: live VFS; MuJoCo allocates `len` bytes that we fill below.
        let rc = unsafe { ffi::mj_makeEmptyFileVFS(self.ptr, cname.as_ptr(), bytes.len() as i32) };
        if rc != 0 {
            return Err(MjError::Invalid(format!(
                "MuJoCo VFS refused file `{filename}` (code {rc})"
            )));
        }
        unsafe {
            let idx = ffi::mj_findFileVFS(self.ptr, cname.as_ptr());
            if idx < 0 {
                return Err(MjError::Invalid(format!(
                    "MuJoCo VFS lost file `{filename}`"
                )));
            }
            let dst = (*self.ptr).filedata[idx as usize] as *mut u8;
            std::ptr::copy_nonoverlapping(bytes.as_ptr(), dst, bytes.len());
        }
        Ok(())
    }
}

impl Drop for Vfs {
    fn drop(&mut self) {
        unsafe {
            ffi::mj_deleteVFS(self.ptr);
            std::alloc::dealloc(self.ptr as *mut u8, std::alloc::Layout::new::<ffi::mjVFS>());
        }
    }
}
