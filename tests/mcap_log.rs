//! MCAP episode logs: written with `checkvla::log`, read back with the mcap crate's readers.

use checkvla::log::{
    read_episode, replay_timeline, topics, ActionRecord, EpisodeLog, EpisodeMeta, EventKind,
    EventRecord, GeomKind, GeomPrimitive, LogError, LogOptions, MonitorRecord, Pose, TickPoses,
    TICK_NS,
};
use serde_json::Value;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// A file in this process's scratch folder, removed when the test that made it ends (the
/// folder itself stays: tests run concurrently in it).
struct TmpFile(PathBuf);

impl std::ops::Deref for TmpFile {
    type Target = PathBuf;
    fn deref(&self) -> &PathBuf {
        &self.0
    }
}

impl AsRef<Path> for TmpFile {
    fn as_ref(&self) -> &Path {
        &self.0
    }
}

impl Drop for TmpFile {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.0);
    }
}

fn tmp_path(name: &str) -> TmpFile {
    let dir = std::env::temp_dir().join(format!("checkvla-mcap-log-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    TmpFile(dir.join(name))
}

fn meta() -> EpisodeMeta {
    let mut extra = BTreeMap::new();
    extra.insert("perturb".to_string(), "slip:0.5@15".to_string());
    EpisodeMeta {
        task: "pick_mug".into(),
        seed: 7,
        mode: "checkvla".into(),
        extra,
    }
}

fn scene() -> Vec<GeomPrimitive> {
    let id = [1.0, 0.0, 0.0, 0.0];
    vec![
        GeomPrimitive {
            entity: "counter".into(),
            kind: GeomKind::Box,
            size: [0.5, 0.3, 0.45],
            pos: [1.0, 0.0, 0.45],
            quat_wxyz: id,
            rgba: [0.6, 0.6, 0.6, 1.0],
            frame: "world".into(),
        },
        GeomPrimitive {
            entity: "mug".into(),
            kind: GeomKind::Cylinder,
            size: [0.04, 0.05, 0.0],
            pos: [0.0; 3],
            quat_wxyz: id,
            rgba: [0.8, 0.2, 0.2, 1.0],
            frame: "obj/mug".into(),
        },
        GeomPrimitive {
            entity: "handle".into(),
            kind: GeomKind::Capsule,
            size: [0.01, 0.1, 0.0],
            pos: [0.0; 3],
            quat_wxyz: id,
            rgba: [0.2, 0.2, 0.2, 1.0],
            frame: "part/drawer_0".into(),
        },
        GeomPrimitive {
            entity: "apple".into(),
            kind: GeomKind::Sphere,
            size: [0.04, 0.0, 0.0],
            pos: [1.1, 0.1, 0.94],
            quat_wxyz: id,
            rgba: [0.1, 0.8, 0.1, 1.0],
            frame: "world".into(),
        },
    ]
}

/// A 12-tick episode: commit at 0, perturbation at 4, trigger at 5, deploy at 8, end at 11.
/// Events are written slightly out of tick order (the end before a late subgoal) on purpose.
fn write_episode(path: &Path, options: LogOptions) {
    let mut log = EpisodeLog::create_with(path, &meta(), options).unwrap();
    log.write_scene(0, &scene()).unwrap();
    let chunk: Vec<Vec<f64>> = (0..5).map(|h| vec![h as f64 * 0.1, -0.2]).collect();
    for tick in 0..12u64 {
        let x = tick as f64 * 0.05;
        let poses = TickPoses {
            world_from_base: Some(Pose::new([x, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0])),
            base_from_ee: Some(Pose::new([0.4, 0.0, 0.8], [0.0, 1.0, 0.0, 0.0])),
            world_from_objects: vec![(
                "obj/mug".into(),
                Pose::new([1.0, 0.1, 0.95], [1.0, 0.0, 0.0, 0.0]),
            )],
            world_from_parts: vec![(
                "part/drawer_0".into(),
                Pose::new([1.2, 0.0, 0.5 + x], [1.0, 0.0, 0.0, 0.0]),
            )],
        };
        log.write_poses(tick, &poses).unwrap();
        log.write_monitor(&MonitorRecord {
            tick,
            r: Some(0.1 * tick as f64),
            delta: Some(0.62),
            discrepancy: if tick == 0 { None } else { Some(0.3) },
            span: tick.min(3) as u32,
            chunk_index: 0,
            h: tick as u32,
            exceedance: Some(0.0),
            mode: "checkvla".into(),
        })
        .unwrap();
        let mut actions = ActionRecord {
            tick,
            executed: vec![x, -0.2],
            ..Default::default()
        };
        if tick == 0 {
            actions.committed = Some(chunk.clone());
            log.write_event(&EventRecord::chunk_commit(0, 0)).unwrap();
        }
        if tick == 4 {
            log.write_event(&EventRecord::perturbation_onset(4, "slip", 0.5))
                .unwrap();
        }
        if tick == 5 {
            log.write_event(&EventRecord::trigger(5, 0.81, 0.62, 1.2))
                .unwrap();
            log.write_event(&EventRecord::rewrite_start(5, 3)).unwrap();
        }
        if tick == 8 {
            actions.rewritten = Some(chunk.clone());
            log.write_event(&EventRecord::deploy(8, 3, 0.05)).unwrap();
            log.write_event(&EventRecord::keyframe_write(8, 2, "deploy"))
                .unwrap();
        }
        log.write_actions(&actions).unwrap();
        if tick == 11 {
            log.write_event(&EventRecord::episode_end(11, "success", true))
                .unwrap();
            log.write_event(&EventRecord::subgoal_done(10, "grasp"))
                .unwrap();
        }
    }
    log.finish().unwrap();
}

fn messages_by_topic(buf: &[u8]) -> BTreeMap<String, Vec<(u64, Value)>> {
    let mut out: BTreeMap<String, Vec<(u64, Value)>> = BTreeMap::new();
    for m in mcap::MessageStream::new(buf).unwrap() {
        let m = m.unwrap();
        let v: Value = serde_json::from_slice(&m.data).unwrap();
        out.entry(m.channel.topic.clone())
            .or_default()
            .push((m.log_time, v));
    }
    out
}

#[test]
fn a_written_episode_reads_back_with_the_declared_schemas_encodings_and_messages() {
    let path = tmp_path("roundtrip.mcap");
    write_episode(&path, LogOptions::default());
    let buf = std::fs::read(&path).unwrap();

    let summary = mcap::Summary::read(&buf).unwrap().expect("summary section");
    let mut channels: BTreeMap<String, (String, String, String)> = BTreeMap::new();
    for c in summary.channels.values() {
        let s = c.schema.as_ref().expect("every channel has a schema");
        assert!(!s.data.is_empty(), "schema {} has no text", s.name);
        let _: Value = serde_json::from_slice(&s.data).expect("schema text is JSON");
        channels.insert(
            c.topic.clone(),
            (
                c.message_encoding.clone(),
                s.name.clone(),
                s.encoding.clone(),
            ),
        );
    }
    let want = [
        ("/tf", "foxglove.FrameTransform"),
        ("/scene", "foxglove.SceneUpdate"),
        ("/monitor", "checkvla.Monitor"),
        ("/events", "checkvla.Event"),
        ("/actions", "checkvla.Action"),
    ];
    assert_eq!(channels.len(), want.len(), "channels: {channels:?}");
    for (topic, schema) in want {
        let got = &channels[topic];
        assert_eq!(
            got,
            &("json".into(), schema.into(), "jsonschema".into()),
            "{topic}"
        );
    }

    let msgs = messages_by_topic(&buf);
    // 4 transforms per tick, one scene, one monitor and one action record per tick, 8 events.
    assert_eq!(msgs["/tf"].len(), 48);
    assert_eq!(msgs["/scene"].len(), 1);
    assert_eq!(msgs["/monitor"].len(), 12);
    assert_eq!(msgs["/actions"].len(), 12);
    assert_eq!(msgs["/events"].len(), 8);

    // Log time is simulated: tick × 100 ms.
    for (topic, list) in &msgs {
        for (t, v) in list {
            if let Some(tick) = v.get("tick").and_then(Value::as_u64) {
                assert_eq!(*t, tick * TICK_NS, "{topic}");
            }
        }
    }

    // /tf: Foxglove field names, quaternion reordered to {x, y, z, w}, timestamp from the tick.
    let (t, ee) = &msgs["/tf"][4 + 1];
    assert_eq!(*t, TICK_NS);
    assert_eq!(ee["parent_frame_id"], "base");
    assert_eq!(ee["child_frame_id"], "end_effector");
    assert_eq!(ee["translation"]["z"], 0.8);
    assert_eq!(ee["rotation"]["x"], 1.0);
    assert_eq!(ee["rotation"]["w"], 0.0);
    assert_eq!(ee["timestamp"]["sec"], 0);
    assert_eq!(ee["timestamp"]["nsec"], 100_000_000);
    let frames: Vec<&str> = msgs["/tf"][..4]
        .iter()
        .map(|(_, v)| v["child_frame_id"].as_str().unwrap())
        .collect();
    assert_eq!(frames, ["base", "end_effector", "obj/mug", "part/drawer_0"]);

    // /scene: one entity per (entity, frame), MuJoCo half-sizes turned into full sizes.
    let scene = &msgs["/scene"][0].1;
    let entities = scene["entities"].as_array().unwrap();
    assert_eq!(entities.len(), 4);
    assert_eq!(entities[0]["frame_id"], "world");
    assert_eq!(entities[0]["cubes"][0]["size"]["z"], 0.9);
    assert_eq!(entities[1]["frame_id"], "obj/mug");
    assert_eq!(entities[1]["cylinders"][0]["size"]["x"], 0.08);
    assert_eq!(entities[1]["cylinders"][0]["size"]["z"], 0.1);
    assert_eq!(entities[2]["cylinders"].as_array().unwrap().len(), 1);
    assert_eq!(entities[2]["spheres"].as_array().unwrap().len(), 2);
    assert_eq!(entities[2]["spheres"][1]["pose"]["position"]["z"], 0.1);
    assert_eq!(entities[3]["spheres"][0]["size"]["y"], 0.08);

    // Our own records read back as the structs that wrote them.
    let mon: MonitorRecord = serde_json::from_value(msgs["/monitor"][0].1.clone()).unwrap();
    assert_eq!(mon.discrepancy, None);
    assert_eq!(mon.mode, "checkvla");
    let act: ActionRecord = serde_json::from_value(msgs["/actions"][8].1.clone()).unwrap();
    assert_eq!(act.rewritten.as_ref().map(Vec::len), Some(5));
    assert!(act.committed.is_none());
    let deploy: EventRecord = serde_json::from_value(
        msgs["/events"]
            .iter()
            .find(|(_, v)| v["kind"] == "deploy")
            .unwrap()
            .1
            .clone(),
    )
    .unwrap();
    assert_eq!(deploy, EventRecord::deploy(8, 3, 0.05));

    let replay = read_episode(&path).unwrap();
    assert_eq!(replay.meta["task"], "pick_mug");
    assert_eq!(replay.meta["seed"], "7");
    assert_eq!(replay.meta["perturb"], "slip:0.5@15");
    assert_eq!(replay.ticks, 12);
}

#[test]
fn the_file_is_written_in_zstd_compressed_chunks() {
    let path = tmp_path("zstd.mcap");
    write_episode(&path, LogOptions::default());
    let buf = std::fs::read(&path).unwrap();
    let mut chunks = 0;
    for record in mcap::read::LinearReader::new(&buf).unwrap() {
        match record.unwrap() {
            mcap::records::Record::Chunk { header, .. } => {
                assert_eq!(header.compression, "zstd");
                chunks += 1;
            }
            mcap::records::Record::Message { .. } => panic!("a message outside a chunk"),
            _ => {}
        }
    }
    assert!(chunks >= 1);
    let summary = mcap::Summary::read(&buf).unwrap().unwrap();
    assert!(summary
        .chunk_indexes
        .iter()
        .all(|c| c.compression == "zstd"));
}

#[test]
fn a_small_chunk_size_splits_the_episode_into_many_chunks() {
    let path = tmp_path("small-chunks.mcap");
    let options = LogOptions {
        chunk_size: 1024,
        ..Default::default()
    };
    write_episode(&path, options);
    let buf = std::fs::read(&path).unwrap();
    let summary = mcap::Summary::read(&buf).unwrap().unwrap();
    assert!(
        summary.chunk_indexes.len() > 5,
        "{}",
        summary.chunk_indexes.len()
    );
    assert_eq!(messages_by_topic(&buf)["/events"].len(), 8);
}

#[test]
fn two_identical_episodes_produce_byte_identical_files() {
    let (a, b) = (tmp_path("same-a.mcap"), tmp_path("same-b.mcap"));
    write_episode(&a, LogOptions::default());
    write_episode(&b, LogOptions::default());
    assert!(std::fs::read(&a).unwrap() == std::fs::read(&b).unwrap());
}

#[test]
fn with_wall_clock_recorded_files_differ_only_in_the_wall_clock_metadata() {
    let options = LogOptions {
        record_wall_clock: true,
        ..Default::default()
    };
    let (a, b) = (tmp_path("wall-a.mcap"), tmp_path("wall-b.mcap"));
    write_episode(&a, options.clone());
    std::thread::sleep(std::time::Duration::from_millis(5));
    write_episode(&b, options);
    let records = |p: &Path| -> Vec<String> {
        let buf = std::fs::read(p).unwrap();
        let mut out = Vec::new();
        for r in mcap::read::LinearReader::new(&buf).unwrap() {
            match r.unwrap() {
                mcap::records::Record::Metadata(m) if m.name == "wall_clock" => {
                    assert!(m.metadata.contains_key("created_unix_ms"));
                }
                // Summary offsets and CRCs shift with the metadata record; compare content.
                r @ (mcap::records::Record::Chunk { .. }
                | mcap::records::Record::Metadata(_)
                | mcap::records::Record::Header(_)) => out.push(format!("{r:?}")),
                _ => {}
            }
        }
        out
    };
    assert_eq!(records(&a), records(&b));
}

#[test]
fn replay_timeline_prints_events_in_tick_order() {
    let path = tmp_path("timeline.mcap");
    write_episode(&path, LogOptions::default());
    let lines = replay_timeline(&path).unwrap();
    for l in &lines {
        println!("{l}");
    }
    assert!(lines[0].starts_with("episode  task=pick_mug seed=7 mode=checkvla"));
    let events = &lines[1..lines.len() - 1];
    assert_eq!(events.len(), 8);
    let ticks: Vec<u64> = events
        .iter()
        .map(|l| {
            let mut words = l.split_whitespace().skip_while(|w| *w != "tick");
            words.nth(1).unwrap().parse().unwrap()
        })
        .collect();
    assert!(ticks.windows(2).all(|w| w[0] <= w[1]), "{ticks:?}");
    assert_eq!(ticks.last(), Some(&11));
    let trigger = events.iter().find(|l| l.contains("trigger")).unwrap();
    assert!(
        trigger.starts_with("t=  0.50 s tick    5  trigger"),
        "{trigger}"
    );
    assert!(trigger.ends_with("r=0.81 δ=0.62 e=1.2"), "{trigger}");
    assert!(events
        .iter()
        .any(|l| l.contains("deploy") && l.contains("d_eff=3")));
    let summary = lines.last().unwrap();
    assert!(
        summary.starts_with("summary  ticks=12 events=8"),
        "{summary}"
    );
    assert!(summary.contains("trigger=1"));
    assert!(summary.ends_with("success"));
    let kinds: Vec<EventKind> = read_episode(&path)
        .unwrap()
        .events
        .iter()
        .map(|e| e.kind)
        .collect();
    assert_eq!(kinds.last(), Some(&EventKind::EpisodeEnd));
}

#[test]
fn a_truncated_or_garbage_file_gives_a_clear_error_naming_it() {
    let good = tmp_path("good.mcap");
    write_episode(&good, LogOptions::default());
    let buf = std::fs::read(&good).unwrap();

    let truncated = tmp_path("truncated.mcap");
    std::fs::write(&truncated, &buf[..buf.len() / 2]).unwrap();
    let err = replay_timeline(&truncated).unwrap_err();
    println!("{err}");
    assert!(matches!(err, LogError::Truncated { .. }), "{err}");
    assert!(err.to_string().contains("truncated.mcap"), "{err}");

    let garbage = tmp_path("garbage.mcap");
    std::fs::write(&garbage, b"this is not an mcap file at all").unwrap();
    let err = replay_timeline(&garbage).unwrap_err();
    println!("{err}");
    assert!(matches!(err, LogError::NotMcap { .. }), "{err}");
    assert!(err.to_string().contains("garbage.mcap"), "{err}");

    let empty = tmp_path("empty.mcap");
    std::fs::write(&empty, b"").unwrap();
    assert!(matches!(
        replay_timeline(&empty).unwrap_err(),
        LogError::NotMcap { .. }
    ));

    // Right magic at both ends, garbage in between.
    let mut mangled = buf.clone();
    let mid = mangled.len() / 2;
    for b in &mut mangled[40..mid] {
        *b ^= 0x5a;
    }
    let mangled_path = tmp_path("mangled.mcap");
    std::fs::write(&mangled_path, &mangled).unwrap();
    let err = replay_timeline(&mangled_path).unwrap_err();
    println!("{err}");
    assert!(err.to_string().contains("mangled.mcap"), "{err}");

    // Cut at every length: never a panic.
    for cut in (0..buf.len()).step_by(97) {
        let p = tmp_path("cut.mcap");
        std::fs::write(&p, &buf[..cut]).unwrap();
        assert!(replay_timeline(&p).is_err(), "cut at {cut}");
    }

    let missing = tmp_path("does-not-exist.mcap");
    let err = replay_timeline(&missing).unwrap_err();
    assert!(err.to_string().contains("does-not-exist.mcap"), "{err}");
}

#[test]
fn a_valid_mcap_file_without_an_events_channel_is_rejected_by_name() {
    let path = tmp_path("foreign.mcap");
    {
        let mut w = mcap::Writer::new(std::io::BufWriter::new(
            std::fs::File::create(&path).unwrap(),
        ))
        .unwrap();
        let s = w.add_schema("x", "jsonschema", b"{}").unwrap();
        let c = w
            .add_channel(s, "/other", "json", &BTreeMap::new())
            .unwrap();
        w.write_to_known_channel(
            &mcap::records::MessageHeader {
                channel_id: c,
                sequence: 0,
                log_time: 0,
                publish_time: 0,
            },
            b"{}",
        )
        .unwrap();
        w.finish().unwrap();
    }
    let err = replay_timeline(&path).unwrap_err();
    assert!(
        matches!(&err, LogError::MissingChannel { topic, .. } if topic == topics::EVENTS),
        "{err}"
    );
}

#[test]
fn dropping_a_log_without_finish_still_leaves_a_readable_file() {
    let path = tmp_path("dropped.mcap");
    {
        let mut log = EpisodeLog::create(&path, &meta()).unwrap();
        log.write_event(&EventRecord::chunk_commit(0, 0)).unwrap();
        log.write_event(&EventRecord::episode_end(3, "timeout", false))
            .unwrap();
    }
    let lines = replay_timeline(&path).unwrap();
    assert_eq!(lines.len(), 4, "{lines:?}");
    assert!(lines[3].ends_with("failure"), "{lines:?}");
}
