//! Tests of the safe MuJoCo layer (src/mujoco) on tiny inline MJCF models.

use std::sync::Arc;

use checkvla::mujoco::{Data, Intrinsics, MjError, Model, RayCamera, Warning};

const PENDULUM: &str = r#"
<mujoco model="pendulum">
  <option timestep="0.005" integrator="implicit"/>
  <worldbody>
    <geom name="floor" type="plane" size="2 2 0.1"/>
    <body name="arm" pos="0 0 1">
      <joint name="hinge" type="hinge" axis="0 1 0" damping="0.1"/>
      <geom name="rod" type="capsule" fromto="0 0 0 0.5 0 0" size="0.03" mass="1"/>
      <site name="tip" pos="0.5 0 0"/>
    </body>
    <body name="cube" pos="0.3 0.6 0.2">
      <freejoint name="cube_free"/>
      <geom name="cube_geom" type="box" size="0.05 0.05 0.05" mass="0.2"/>
    </body>
  </worldbody>
  <actuator>
    <motor name="torque" joint="hinge" gear="1" ctrlrange="-5 5" ctrllimited="true"/>
  </actuator>
</mujoco>"#;

fn pendulum() -> Arc<Model> {
    Arc::new(Model::from_xml_str("pendulum", PENDULUM).expect("pendulum loads"))
}

/// Run `n` steps with a control pattern that depends only on the step index.
fn run(data: &mut Data, start: usize, n: usize) -> Vec<Vec<f64>> {
    let mut states = Vec::new();
    for i in start..start + n {
        data.ctrl_mut()[0] = 3.0 * ((i as f64) * 0.05).sin();
        data.step().unwrap();
        let mut s = data.qpos().to_vec();
        s.extend_from_slice(data.qvel());
        states.push(s);
    }
    states
}

fn bits(states: &[Vec<f64>]) -> Vec<Vec<u64>> {
    states
        .iter()
        .map(|s| s.iter().map(|x| x.to_bits()).collect())
        .collect()
}

#[test]
fn library_and_header_are_mujoco_2_2() {
    let v = checkvla::mujoco::library_version();
    assert!((220..230).contains(&v), "library version {v}");
    assert!(checkvla::mujoco::HEADER_VERSION.starts_with("22"));
}

#[test]
fn invalid_mjcf_gives_an_error_with_mujocos_message() {
    let err = Model::from_xml_str("broken", "<mujoco><worldbody><bogus/></worldbody></mujoco>")
        .err()
        .expect("must fail");
    let msg = err.to_string();
    assert!(matches!(err, MjError::Load { .. }), "{msg}");
    assert!(msg.contains("broken"), "names the model: {msg}");
    assert!(
        msg.to_lowercase().contains("unrecognized") || msg.contains("bogus"),
        "carries MuJoCo's text: {msg}"
    );

    let err = Model::from_xml_str("not-xml", "this is not xml <<<")
        .err()
        .unwrap();
    assert!(matches!(err, MjError::Load { .. }));
    assert!(err.to_string().len() > "MuJoCo could not load model `not-xml`: ".len());
}

#[test]
fn a_missing_file_is_a_load_error_not_a_crash() {
    let err = Model::from_file(std::path::Path::new("/nonexistent/kitchen.xml"))
        .err()
        .unwrap();
    assert!(err.to_string().contains("not found"));
}

#[test]
fn unknown_names_give_an_error_with_suggestions() {
    let m = pendulum();
    let err = m.joint("hinje").err().unwrap();
    let msg = err.to_string();
    assert!(msg.contains("no joint named `hinje`"), "{msg}");
    assert!(msg.contains("`hinge`"), "suggests the closest name: {msg}");
    let err = m.body("cub").err().unwrap().to_string();
    assert!(err.contains("`cube`"), "{err}");
    assert!(m.site("tip").is_ok() && m.actuator("torque").is_ok() && m.geom("rod").is_ok());
}

#[test]
fn two_runs_from_the_same_state_and_controls_are_bit_identical() {
    let m = pendulum();
    let mut a = Data::new(&m).unwrap();
    let mut b = Data::new(&m).unwrap();
    a.qvel_mut()[0] = 1.0;
    b.qvel_mut()[0] = 1.0;
    assert_eq!(bits(&run(&mut a, 0, 400)), bits(&run(&mut b, 0, 400)));
}

#[test]
fn snapshot_then_diverge_then_restore_replays_bit_for_bit() {
    let m = pendulum();
    let mut d = Data::new(&m).unwrap();
    d.qvel_mut()[0] = 2.0;
    run(&mut d, 0, 100); // the cube lands and rests in contact: warm start matters
    let snap = d.snapshot();
    let reference = run(&mut d, 100, 300);
    // diverge: different controls, an applied force and a kick
    d.restore(&snap).unwrap();
    for _ in 0..50 {
        d.ctrl_mut()[0] = -5.0;
        d.xfrc_applied_mut()[6 * 2 + 2] = 30.0;
        d.step().unwrap();
    }
    assert_ne!(d.qpos(), &snap.qpos[..]);
    d.restore(&snap).unwrap();
    let replay = run(&mut d, 100, 300);
    assert_eq!(bits(&reference), bits(&replay));
}

#[test]
fn restore_refuses_a_snapshot_of_another_model() {
    let m = pendulum();
    let other = Arc::new(
        Model::from_xml_str(
            "ball",
            "<mujoco><worldbody><body><freejoint/><geom size='0.1'/></body></worldbody></mujoco>",
        )
        .unwrap(),
    );
    let snap = Data::new(&other).unwrap().snapshot();
    let err = Data::new(&m).unwrap().restore(&snap).err().unwrap();
    assert!(matches!(err, MjError::SnapshotMismatch { .. }), "{err}");
}

#[test]
fn a_deliberately_unstable_model_is_reported_unstable_not_a_crash() {
    // A stiff spring on a light body under explicit Euler with a huge timestep diverges.
    let xml = r#"
    <mujoco model="unstable">
      <option timestep="0.05" integrator="Euler"/>
      <worldbody>
        <body name="b">
          <joint name="s" type="slide" axis="1 0 0" stiffness="1e9"/>
          <geom type="sphere" size="0.05" mass="0.001" contype="0" conaffinity="0"/>
        </body>
      </worldbody>
    </mujoco>"#;
    let m = Arc::new(Model::from_xml_str("unstable", xml).unwrap());
    let mut d = Data::new(&m).unwrap();
    d.qpos_mut()[0] = 0.1;
    let mut unstable = false;
    for _ in 0..500 {
        let r = d.step().expect("no fatal error");
        if r.is_unstable() {
            unstable = true;
            assert!(
                r.warnings.iter().any(|(w, _)| matches!(
                    w,
                    Warning::BadQacc | Warning::BadQpos | Warning::BadQvel
                )) || r.nonfinite
            );
            break;
        }
    }
    assert!(unstable, "divergence must be reported");
}

#[test]
fn a_nan_control_is_reported() {
    let m = pendulum();
    let mut d = Data::new(&m).unwrap();
    d.ctrl_mut()[0] = f64::NAN;
    let r = d.step().unwrap();
    assert!(r.is_unstable(), "{r:?}");
}

#[test]
fn a_fatal_mujoco_error_comes_back_as_an_error_naming_model_and_call() {
    // A stack that suffices to compile but not for the contacts of falling boxes makes
    // mj_step raise mju_error ("Stack overflow"); without the shim MuJoCo would exit().
    let xml = r#"
    <mujoco model="tiny_stack">
      <size nstack="500"/>
      <worldbody>
        <geom type="plane" size="1 1 0.1"/>
        <body pos="0 0 0.1"><freejoint/><geom type="box" size="0.1 0.1 0.1"/></body>
        <body pos="0 0 0.35"><freejoint/><geom type="box" size="0.1 0.1 0.1"/></body>
      </worldbody>
    </mujoco>"#;
    let m = Arc::new(Model::from_xml_str("tiny_stack", xml).expect("compiles"));
    let mut d = Data::new(&m).unwrap();
    let e = (0..100)
        .find_map(|_| d.step().err())
        .expect("mj_step must fail with a fatal error");
    let msg = e.to_string();
    assert!(matches!(e, MjError::Fatal { .. }), "{msg}");
    assert!(
        msg.contains("tiny_stack") && msg.contains("mj_step") && msg.contains("Stack"),
        "{msg}"
    );
    // poisoned until reset, then usable again
    assert!(matches!(d.step(), Err(MjError::Poisoned { .. })));
    d.reset().unwrap();
    assert!(d.forward().is_ok());
}

#[test]
fn jacobian_of_a_site_matches_finite_differences() {
    let m = pendulum();
    let mut d = Data::new(&m).unwrap();
    let tip = m.site("tip").unwrap();
    let hinge = m.joint("hinge").unwrap();
    let qadr = m.jnt_qposadr(hinge);
    let dadr = m.jnt_dofadr(hinge);
    d.qpos_mut()[qadr] = 0.3;
    d.forward().unwrap();
    let (jacp, _jacr) = d.jac_site(tip).unwrap();
    let p0 = d.site_xpos(tip);
    let h = 1e-6;
    d.qpos_mut()[qadr] += h;
    d.forward().unwrap();
    let p1 = d.site_xpos(tip);
    let nv = m.nv();
    for r in 0..3 {
        let fd = (p1[r] - p0[r]) / h;
        assert!(
            (fd - jacp[r * nv + dadr]).abs() < 1e-4 + 1e-4 * fd.abs(),
            "row {r}: fd {fd} vs {}",
            jacp[r * nv + dadr]
        );
    }
}

const CAMERA_SCENE: &str = r#"
<mujoco model="camera_scene">
  <worldbody>
    <geom name="floor" type="plane" size="5 5 0.1" pos="0 0 0"/>
    <body name="box" pos="0 0 0.25">
      <geom name="box_geom" type="box" size="0.2 0.2 0.25"/>
    </body>
    <body name="ball" pos="0 0 -0.5">
      <geom name="ball_geom" type="sphere" size="0.05"/>
    </body>
    <site name="cam" pos="0 0 2" euler="0 0 0"/>
    <site name="side_cam" pos="3 0 0.2" xyaxes="0 1 0 0 0 1"/>
  </worldbody>
</mujoco>"#;

#[test]
fn ray_camera_depth_matches_an_analytic_plane_and_box() {
    let m = Arc::new(Model::from_xml_str("camera_scene", CAMERA_SCENE).unwrap());
    let mut d = Data::new(&m).unwrap();
    d.forward().unwrap();
    let intr = Intrinsics {
        width_px: 33,
        height_px: 25,
        fovy_rad: 60f64.to_radians(),
        max_range_m: 10.0,
    };
    let cam = RayCamera::new(m.site("cam").unwrap(), intr);
    let depth = cam.depth_image(&d);
    assert_eq!(depth.len(), 33 * 25);
    // centre pixel sees the box top at z = 0.5: z-depth 1.5
    let centre = depth[12 * 33 + 16];
    assert!((centre - 1.5).abs() < 1e-6, "box top depth {centre}");
    // a corner pixel sees the floor: z-depth equals the camera height, 2.0 (z-depth, not range)
    let corner = depth[0];
    assert!((corner - 2.0).abs() < 1e-6, "floor depth {corner}");
    // every pixel is one of the two analytic values
    assert!(depth
        .iter()
        .all(|&z| (z - 1.5).abs() < 1e-6 || (z - 2.0).abs() < 1e-6));
    // projection of a point straight below lands at the image centre
    let p = cam.project(&d, [0.0, 0.0, 0.0]).unwrap();
    assert!(
        (p.u_px - 16.5).abs() < 1e-9
            && (p.v_px - 12.5).abs() < 1e-9
            && (p.depth_m - 2.0).abs() < 1e-12
    );
}

#[test]
fn visibility_respects_occlusion_and_the_field_of_view() {
    let m = Arc::new(Model::from_xml_str("camera_scene", CAMERA_SCENE).unwrap());
    let mut d = Data::new(&m).unwrap();
    d.forward().unwrap();
    let intr = Intrinsics {
        width_px: 32,
        height_px: 24,
        fovy_rad: 60f64.to_radians(),
        max_range_m: 10.0,
    };
    let top = RayCamera::new(m.site("cam").unwrap(), intr);
    let box_body = m.body("box").unwrap();
    // the box top is visible; a point under the box (inside the floor's half-space) is occluded
    assert!(top.visible(&d, [0.0, 0.0, 0.5], Some(box_body), 1e-3));
    assert!(
        !top.visible(&d, [0.0, 0.0, 0.1], None, 1e-3),
        "inside the box: occluded by its top"
    );
    assert!(
        top.visible(&d, [0.0, 0.0, 0.1], Some(box_body), 1e-3),
        "a point of the box itself counts as seen"
    );
    // a floor point beside the box is visible; one far outside the frustum is not
    assert!(top.visible(&d, [0.6, 0.0, 0.0], None, 1e-3));
    assert!(
        !top.visible(&d, [4.0, 0.0, 0.0], None, 1e-3),
        "outside the field of view"
    );
    // the side camera looks along -x: the box hides a point behind it, not one beside it
    let side = RayCamera::new(m.site("side_cam").unwrap(), intr);
    assert!(
        !side.visible(&d, [-0.5, 0.0, 0.2], None, 1e-3),
        "behind the box"
    );
    assert!(
        side.visible(&d, [-0.5, 1.0, 0.2], None, 1e-3),
        "beside the box"
    );
    // behind the camera
    assert!(!side.visible(&d, [4.0, 0.0, 0.2], None, 1e-3));
}
