use super::*;
use crate::policy::Timings;
use crate::ros::msg::Image;
use crate::ros::transport::FakeBus;

const MS: Duration = Duration::from_millis(1);

fn cfg() -> NodeConfig {
    NodeConfig {
        instruction: Some("go".into()),
        max_linear_accel: 0.0,
        max_angular_accel: 0.0,
        ..NodeConfig::default()
    }
}

fn decision(linear_x: f32, angular_z: f32) -> Decision {
    Decision {
        action: Action {
            linear_x,
            angular_z,
        },
        tokens: vec![],
        refused: None,
        timings: Timings::default(),
    }
}

fn running(c: &mut Controller, d: Decision) {
    c.on_decision(&d, 100 * MS);
    assert_eq!(c.tick(110 * MS, Some(100 * MS)).1, CmdState::Running);
}

#[test]
fn zero_at_start_before_any_command() {
    let mut c = Controller::new(&cfg());
    assert_eq!(
        c.tick(Duration::ZERO, None),
        (Action::ZERO, CmdState::Start)
    );
    // Frames alone do not move the robot.
    assert_eq!(
        c.tick(50 * MS, Some(40 * MS)),
        (Action::ZERO, CmdState::Start)
    );
}

#[test]
fn the_latest_valid_command_is_held_between_inferences() {
    let mut c = Controller::new(&cfg());
    c.on_decision(&decision(0.3, -0.4), 100 * MS);
    for t in [110, 200, 350, 500] {
        let (a, s) = c.tick(t * MS, Some(90 * MS + (t - 100) * MS));
        assert_eq!((a.linear_x, a.angular_z, s), (0.3, -0.4, CmdState::Running));
    }
}

#[test]
fn zero_when_the_newest_frame_is_stale() {
    let mut c = Controller::new(&cfg()); // frame_timeout 0.5 s
    c.on_decision(&decision(0.3, 0.1), 100 * MS);
    assert_eq!(c.tick(590 * MS, Some(100 * MS)).1, CmdState::Running);
    assert_eq!(
        c.tick(601 * MS, Some(100 * MS)),
        (Action::ZERO, CmdState::StaleFrame)
    );
    // A fresh frame and the held command bring motion back.
    assert_eq!(c.tick(620 * MS, Some(615 * MS)).1, CmdState::Running);
}

#[test]
fn zero_when_inference_produces_nothing_within_the_timeout() {
    let mut c = Controller::new(&cfg()); // inference_timeout 1.0 s
    c.on_decision(&decision(0.3, 0.1), 100 * MS);
    // Frames keep arriving, but the model is stuck.
    assert_eq!(c.tick(1100 * MS, Some(1090 * MS)).1, CmdState::Running);
    assert_eq!(
        c.tick(1101 * MS, Some(1095 * MS)),
        (Action::ZERO, CmdState::InferenceTimeout)
    );
    c.on_decision(&decision(0.2, 0.0), 1200 * MS);
    assert_eq!(c.tick(1210 * MS, Some(1200 * MS)).0.linear_x, 0.2);
}

#[test]
fn zero_when_the_parser_refuses_or_the_output_is_not_finite() {
    let mut c = Controller::new(&cfg());
    running(&mut c, decision(0.3, 0.1));
    let mut refused = decision(0.0, 0.0);
    refused.refused = Some("no end token".into());
    c.on_decision(&refused, 200 * MS);
    assert_eq!(
        c.tick(210 * MS, Some(200 * MS)),
        (Action::ZERO, CmdState::Refused)
    );
    running(&mut c, decision(0.3, 0.1));
    c.on_decision(&decision(f32::NAN, 0.1), 200 * MS);
    assert_eq!(
        c.tick(210 * MS, Some(200 * MS)),
        (Action::ZERO, CmdState::Refused)
    );
    running(&mut c, decision(0.3, 0.1));
    c.on_failure(200 * MS);
    assert_eq!(
        c.tick(210 * MS, Some(200 * MS)),
        (Action::ZERO, CmdState::Failed)
    );
}

#[test]
fn zero_on_shutdown() {
    let mut c = Controller::new(&cfg());
    running(&mut c, decision(0.3, 0.1));
    c.shutdown();
    assert_eq!(
        c.tick(120 * MS, Some(115 * MS)),
        (Action::ZERO, CmdState::Shutdown)
    );
}

#[test]
fn velocity_is_clamped_to_the_limits() {
    let mut c = Controller::new(&cfg()); // 1.0 m/s, 2.0 rad/s
    c.on_decision(&decision(5.0, -9.0), 100 * MS);
    let (a, _) = c.tick(110 * MS, Some(100 * MS));
    assert_eq!((a.linear_x, a.angular_z), (1.0, -2.0));
}

#[test]
fn acceleration_is_rate_limited_but_safety_zeros_are_immediate() {
    let mut c = Controller::new(&NodeConfig {
        max_linear_accel: 2.0,
        max_angular_accel: 4.0,
        ..cfg()
    });
    c.on_decision(&decision(1.0, -1.0), 100 * MS);
    c.tick(100 * MS, Some(100 * MS)); // dt 0 on the first tick
    let (a, _) = c.tick(110 * MS, Some(100 * MS));
    assert!((a.linear_x - 0.02).abs() < 1e-6, "{a:?}");
    assert!((a.angular_z + 0.04).abs() < 1e-6, "{a:?}");
    let mut last = a;
    for i in 2..=60 {
        last = c.tick((100 + 10 * i) * MS, Some((100 + 10 * i) * MS)).0;
    }
    assert_eq!(last.linear_x, 1.0); // 0.5 s at 2 m/s^2
    assert_eq!(last.angular_z, -1.0);
    // Stale: straight to zero, no ramp.
    let (z, s) = c.tick(1300 * MS, Some(700 * MS));
    assert_eq!((z, s), (Action::ZERO, CmdState::StaleFrame));
}

#[test]
fn the_newest_frame_wins_and_older_ones_are_counted_as_dropped() {
    let slot = FrameSlot::default();
    for i in 0..5u8 {
        slot.put(Frame {
            image: RgbImage::from_pixel(1, 1, image::Rgb([i, 0, 0])),
            received: u32::from(i) * MS,
        });
    }
    assert_eq!(slot.counts(), (5, 4));
    assert_eq!(slot.newest(), Some(4 * MS));
    let f = slot.take(Duration::ZERO).unwrap();
    assert_eq!(f.image.get_pixel(0, 0).0[0], 4);
    assert!(slot.take(MS).is_none(), "a frame is inferred at most once");
    slot.close();
    assert!(slot.take(Duration::from_secs(10)).is_none());
}

/// Deterministic stand-in for a model: forward speed from the mean red, yaw from the mean
/// blue; refuses frames that are all green. Records the instructions it saw.
struct MeanColour(Arc<Mutex<Vec<String>>>);

impl Policy for MeanColour {
    fn act(&mut self, frame: &RgbImage, instruction: &str) -> crate::Result<Decision> {
        self.0.lock().unwrap().push(instruction.to_string());
        let n = (frame.width() * frame.height()) as f32;
        let mean = |c: usize| frame.pixels().map(|p| p.0[c] as f32).sum::<f32>() / n / 255.0;
        let mut d = decision(mean(0), mean(2));
        if mean(1) > 0.99 {
            d.refused = Some("green".into());
        }
        Ok(d)
    }
}

fn image(encoding: &str, px: &[u8]) -> Image {
    Image {
        height: 2,
        width: 2,
        encoding: encoding.into(),
        step: 2 * px.len() as u32,
        data: serde_bytes::ByteBuf::from(px.repeat(4)),
        ..Image::default()
    }
}

#[test]
fn frames_drive_commands_through_the_transport_callbacks() {
    let clock = Arc::new(FakeClock::default());
    let node = Node::new(cfg(), clock.clone());
    let seen = Arc::new(Mutex::new(vec![]));
    let mut policy = MeanColour(seen.clone());
    let bus = FakeBus::default();
    let mut t = bus.clone();
    let n = Arc::clone(&node);
    t.subscribe_image("camera/image_raw", Box::new(move |m| n.on_image(&m)))
        .unwrap();
    let n = Arc::clone(&node);
    t.subscribe_string("instruction", Box::new(move |s| n.on_instruction(s)))
        .unwrap();

    // bgr8 blue-ish pixel: B=255, G=0, R=51 -> rgb (51, 0, 255).
    bus.send_image("camera/image_raw", &image("bgr8", &[255, 0, 51]));
    assert!(node.infer_once(&mut policy, Duration::ZERO));
    clock.advance(10 * MS);
    let (msg, state) = node.tick();
    assert_eq!(state, CmdState::Running);
    let tw = msg.twist();
    assert!((tw.linear.x - 0.2).abs() < 1e-6 && (tw.angular.z - 1.0).abs() < 1e-6);

    // A refused output stops the robot.
    bus.send_image("camera/image_raw", &image("rgb8", &[0, 255, 0]));
    node.infer_once(&mut policy, Duration::ZERO);
    assert_eq!(node.tick().1, CmdState::Refused);

    // Unsupported encodings are rejected, counted, and never reach the policy.
    bus.send_image("camera/image_raw", &image("16UC1", &[1, 2]));
    assert!(!node.infer_once(&mut policy, Duration::ZERO));
    assert_eq!(node.rejected.lock().unwrap().0, 1);

    bus.send_string("instruction", "turn left");
    bus.send_image("camera/image_raw", &image("mono8", &[255]));
    node.infer_once(&mut policy, Duration::ZERO);
    assert_eq!(*seen.lock().unwrap(), ["go", "go", "turn left"]);

    // A CompressedImage (PNG) reaches the policy too; undecodable bytes are rejected.
    let n = Arc::clone(&node);
    t.subscribe_compressed_image("camera/compressed", Box::new(move |m| n.on_compressed(&m)))
        .unwrap();
    let mut png = Vec::new();
    image::RgbImage::from_pixel(2, 2, image::Rgb([51, 0, 255]))
        .write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)
        .unwrap();
    let compressed = |data: Vec<u8>| msg::CompressedImage {
        format: "png".into(),
        data: serde_bytes::ByteBuf::from(data),
        ..msg::CompressedImage::default()
    };
    bus.send_compressed("camera/compressed", &compressed(png));
    assert!(node.infer_once(&mut policy, Duration::ZERO));
    assert_eq!(seen.lock().unwrap().len(), 4);
    bus.send_compressed("camera/compressed", &compressed(vec![1, 2, 3]));
    assert!(!node.infer_once(&mut policy, Duration::ZERO));
    assert_eq!(node.rejected.lock().unwrap().0, 2);
}

#[test]
fn run_publishes_zero_first_and_zeros_on_shutdown() {
    let node = Node::new(
        NodeConfig {
            publish_rate_hz: 200.0,
            status_interval_s: 0.0,
            ..cfg()
        },
        Arc::new(SystemClock::new()),
    );
    let bus = FakeBus::default();
    let stop = Arc::new(AtomicBool::new(false));
    let (b, s, n) = (bus.clone(), Arc::clone(&stop), Arc::clone(&node));
    let feeder = std::thread::spawn(move || {
        // Frames sent before `run` subscribes go nowhere; count the ones that arrived.
        while n.slot.counts().0 < 40 {
            b.send_image("camera/image_raw", &image("rgb8", &[128, 0, 64]));
            std::thread::sleep(5 * MS);
        }
        s.store(true, Ordering::Relaxed);
    });
    let mut t = bus.clone();
    let policy = Box::new(MeanColour(Arc::default()));
    let report = node.run(&mut t, policy, stop).unwrap();
    feeder.join().unwrap();
    let out: Vec<Twist> = bus.published("cmd_vel").iter().map(|m| m.twist()).collect();
    assert_eq!(out[0], Twist::default(), "zero before the first frame");
    assert!(out.iter().any(|t| t.linear.x > 0.4), "the policy drove");
    let tail = &out[out.len() - SHUTDOWN_ZEROS..];
    assert!(tail.iter().all(|t| *t == Twist::default()), "{tail:?}");
    assert_eq!(report.heartbeats as usize + 1, out.len());
    assert!(report.inferences > 0 && report.frames_received == 40);
    assert_eq!(
        report.ticks_by_state.get("Shutdown"),
        Some(&(SHUTDOWN_ZEROS as u64))
    );
}
