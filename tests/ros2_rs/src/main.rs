//! A ROS 2 robot and two ROS 2 tools on hiroz, the code on the far side of the project's ROS 2 gateway
//! and tracker in tests (so what they speak is checked against an rmw_zenoh implementation they did not write).
//!
//!   swarm-ros2-robot robot  --connect E --namespace /r0 [--twist plain|stamped] [--pose-topic T] [--rate HZ]
//!                           [--max-wheel M/S] [--axle M] [--x M --y M --theta RAD] [--odom-gap FROM,FOR] [--domain N]
//!       subscribes <ns>/cmd_vel (Twist or TwistStamped), integrates a unicycle whose wheels are limited to
//!       --max-wheel (both scaled, curvature kept), publishes <ns>/odom (nav_msgs/Odometry, in the odometry frame
//!       that starts at its first pose) and, with --pose-topic, a motion-capture PoseStamped in the arena frame.
//!       Its odometry is silent from FROM s after its start for FOR s (--odom-gap: a driver that hangs and
//!       comes back), one {"event":"odom_gap",...} line at each edge. Every command it
//!       receives is one JSON line on stdout ({"event":"cmd_vel",...}): what the robot itself got.
//!   swarm-ros2-robot graph  --connect E --node NAME [--timeout S]
//!       waits until the ROS 2 graph (liveliness tokens) has a node NAME, prints the nodes, the topics and that
//!       node's own publishers and subscriptions (name, DDS type) as JSON.
//!   swarm-ros2-robot listen --connect E --topic T [--type pose|pose_cov] [--count N] [--timeout S]
//!       subscribes PoseStamped (or PoseWithCovarianceStamped) on T and prints each as a JSON line (x, y, yaw,
//!       frame_id, stamp; with pose_cov the 36 covariance entries too).
//!
//! Ends on stdin's end-of-file or SIGTERM (the default action); no multicast scouting, client mode.

use std::collections::HashMap;
use std::io::{Read, Write};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use hiroz::context::{ZContext, ZContextBuilder};
use hiroz::entity::EndpointKind;
use hiroz::Builder;
use hiroz_msgs::geometry_msgs::{PoseStamped, PoseWithCovarianceStamped, Twist, TwistStamped};
use hiroz_msgs::nav_msgs::Odometry;

type Res<T> = Result<T, Box<dyn std::error::Error + Send + Sync>>;

fn args() -> (String, HashMap<String, String>) {
    let mut it = std::env::args().skip(1);
    let cmd = it.next().unwrap_or_default();
    let mut opts = HashMap::new();
    while let Some(k) = it.next() {
        let key = k.trim_start_matches("--").to_string();
        let v = it.next().unwrap_or_else(|| fail(&format!("{k} needs a value")));
        opts.insert(key, v);
    }
    (cmd, opts)
}

fn fail(msg: &str) -> ! {
    eprintln!("swarm-ros2-robot: {msg}");
    std::process::exit(2)
}

fn num(o: &HashMap<String, String>, k: &str, default: f64) -> f64 {
    o.get(k).map_or(default, |v| v.parse().unwrap_or_else(|_| fail(&format!("--{k}: not a number: {v}"))))
}

fn context(o: &HashMap<String, String>) -> Res<ZContext> {
    let connect = o.get("connect").unwrap_or_else(|| fail("--connect ENDPOINT is required"));
    let domain = num(o, "domain", 0.0) as usize;
    Ok(ZContextBuilder::default()
        .with_mode("client")
        .with_connect_endpoints([connect.clone()])
        .disable_multicast_scouting()
        .with_domain_id(domain)
        .build()?)
}

fn out(line: String) {
    let mut s = std::io::stdout().lock();
    let _ = writeln!(s, "{line}");
    let _ = s.flush();
}

fn now_s() -> f64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map(|d| d.as_secs_f64()).unwrap_or(0.0)
}

/// stdin's end-of-file sets the flag: the test that started us closes it to end us
fn stdin_closed() -> Arc<AtomicBool> {
    let flag = Arc::new(AtomicBool::new(false));
    let f = flag.clone();
    std::thread::spawn(move || {
        let mut buf = [0u8; 64];
        let mut stdin = std::io::stdin();
        while let Ok(n) = stdin.read(&mut buf) {
            if n == 0 {
                break;
            }
        }
        f.store(true, Ordering::SeqCst);
    });
    flag
}

fn yaw_quat(theta: f64) -> (f64, f64) {
    ((0.5 * theta).sin(), (0.5 * theta).cos()) // (z, w) of a rotation about z
}

fn quat_yaw(x: f64, y: f64, z: f64, w: f64) -> f64 {
    (2.0 * (w * z + x * y)).atan2(1.0 - 2.0 * (y * y + z * z))
}

fn stamp(t: f64) -> (i32, u32) {
    (t.floor() as i32, ((t - t.floor()) * 1e9) as u32)
}

fn robot(o: HashMap<String, String>) -> Res<()> {
    let ctx = context(&o)?;
    let ns = o.get("namespace").cloned().unwrap_or_default();
    let node_name = o.get("node").cloned().unwrap_or_else(|| "test_robot".into());
    let stamped = match o.get("twist").map(String::as_str).unwrap_or("plain") {
        "plain" => false,
        "stamped" => true,
        other => fail(&format!("--twist: plain or stamped, not {other}")),
    };
    let rate = num(&o, "rate", 50.0);
    let max_wheel = num(&o, "max-wheel", 0.3);
    let axle = num(&o, "axle", 0.0888);
    let (gap_from, gap_for) = match o.get("odom-gap") {
        None => (f64::INFINITY, 0.0),
        Some(v) => {
            let p: Vec<f64> = v.split(',').map(|x| x.parse().unwrap_or_else(|_| fail(&format!("--odom-gap FROM,FOR: {v}")))).collect();
            if p.len() != 2 {
                fail(&format!("--odom-gap FROM,FOR: {v}"));
            }
            (p[0], p[1])
        }
    };
    let mut in_gap = false;
    let (mut x, mut y, mut th) = (num(&o, "x", 0.0), num(&o, "y", 0.0), num(&o, "theta", 0.0));
    let (x0, y0, th0) = (x, y, th);

    let mut node = ctx.create_node(&node_name);
    if !ns.is_empty() {
        node = node.with_namespace(&ns);
    }
    let node = node.build()?;
    let odom_pub = node.create_pub::<Odometry>("odom").build()?;
    let pose_pub = match o.get("pose-topic") {
        Some(t) => Some(node.create_pub::<PoseStamped>(t).build()?),
        None => None,
    };
    let sub_plain = if stamped { None } else { Some(node.create_sub::<Twist>("cmd_vel").build()?) };
    let sub_stamped = if stamped { Some(node.create_sub::<TwistStamped>("cmd_vel").build()?) } else { None };
    out(format!("{{\"event\":\"ready\",\"t\":{:.6}}}", now_s()));

    let closed = stdin_closed();
    let period = Duration::from_secs_f64(1.0 / rate);
    let start = Instant::now();
    let mut next = start + period;
    let mut last = Instant::now();
    let (mut u, mut w) = (0.0f64, 0.0f64);
    while !closed.load(Ordering::SeqCst) {
        // every command that arrives before the next period, in order
        loop {
            let left = next.saturating_duration_since(Instant::now());
            if left.is_zero() {
                break;
            }
            let got = if let Some(s) = &sub_plain {
                s.recv_timeout(left).ok().map(|t| (t.linear.x, t.angular.z, None))
            } else {
                sub_stamped.as_ref().unwrap().recv_timeout(left).ok().map(|t| {
                    let st = t.header.stamp.sec as f64 + t.header.stamp.nanosec as f64 * 1e-9;
                    (t.twist.linear.x, t.twist.angular.z, Some(st))
                })
            };
            if let Some((cu, cw, st)) = got {
                // the wheel limit of a real base: both wheels scaled by one factor, the curvature kept
                let (l, r) = (cu - 0.5 * axle * cw, cu + 0.5 * axle * cw);
                let m = l.abs().max(r.abs());
                let k = if m > max_wheel { max_wheel / m } else { 1.0 };
                u = 0.5 * (l + r) * k;
                w = (r - l) / axle * k;
                let st = st.map_or("null".to_string(), |v| format!("{v:.6}"));
                out(format!(
                    "{{\"event\":\"cmd_vel\",\"u\":{cu:.9},\"omega\":{cw:.9},\"stamp\":{st},\"t\":{:.6}}}",
                    now_s()
                ));
            }
        }
        next += period;
        let t_now = Instant::now();
        let dt = (t_now - last).as_secs_f64();
        last = t_now;
        x += u * th.cos() * dt;
        y += u * th.sin() * dt;
        th = (th + w * dt + std::f64::consts::PI).rem_euclid(2.0 * std::f64::consts::PI) - std::f64::consts::PI;
        let t = now_s();
        let (sec, nanosec) = stamp(t);
        let since = (t_now - start).as_secs_f64();
        let gap = since >= gap_from && since < gap_from + gap_for;
        if gap != in_gap {
            in_gap = gap;
            out(format!("{{\"event\":\"odom_gap\",\"silent\":{gap},\"t\":{:.6}}}", now_s()));
        }
        if !gap {
            // the odometry frame starts at the first pose (a real base's dead reckoning)
            let (c, s) = (th0.cos(), th0.sin());
            let (dx, dy) = (x - x0, y - y0);
            let (oz, ow) = yaw_quat(th - th0);
            let mut m = Odometry::default();
            m.header.stamp.sec = sec;
            m.header.stamp.nanosec = nanosec;
            m.header.frame_id = "odom".into();
            m.child_frame_id = "base_link".into();
            m.pose.pose.position.x = c * dx + s * dy;
            m.pose.pose.position.y = -s * dx + c * dy;
            m.pose.pose.orientation.z = oz;
            m.pose.pose.orientation.w = ow;
            m.twist.twist.linear.x = u;
            m.twist.twist.angular.z = w;
            odom_pub.publish(&m)?;
        }
        if let Some(p) = &pose_pub {
            let (qz, qw) = yaw_quat(th);
            let mut m = PoseStamped::default();
            m.header.stamp.sec = sec;
            m.header.stamp.nanosec = nanosec;
            m.header.frame_id = "world".into();
            m.pose.position.x = x;
            m.pose.position.y = y;
            m.pose.orientation.z = qz;
            m.pose.orientation.w = qw;
            p.publish(&m)?;
        }
    }
    out(format!("{{\"event\":\"end\",\"t\":{:.6}}}", now_s()));
    Ok(())
}

fn json_pairs(v: &[(String, String)]) -> String {
    let items: Vec<String> = v.iter().map(|(a, b)| format!("[{a:?},{b:?}]")).collect();
    format!("[{}]", items.join(","))
}

fn graph(o: HashMap<String, String>) -> Res<()> {
    let ctx = context(&o)?;
    let want = o.get("node").cloned().unwrap_or_else(|| fail("--node NAME is required"));
    let timeout = num(&o, "timeout", 10.0);
    let deadline = Instant::now() + Duration::from_secs_f64(timeout);
    let g = ctx.graph();
    loop {
        let nodes = g.get_node_names();
        let found = nodes.iter().any(|(n, _)| *n == want);
        if found || Instant::now() >= deadline {
            // the topics come with the node's tokens, which may arrive a moment after its own
            std::thread::sleep(Duration::from_millis(300));
            let nodes = g.get_node_names();
            let topics = g.get_topic_names_and_types();
            let ns = nodes.iter().find(|(n, _)| *n == want).map(|(_, ns)| ns.clone()).unwrap_or_default();
            let key = (ns.clone(), want.clone());
            let pubs = g.get_names_and_types_by_node(key.clone(), EndpointKind::Publisher);
            let subs = g.get_names_and_types_by_node(key, EndpointKind::Subscription);
            out(format!(
                "{{\"found\":{found},\"nodes\":{},\"topics\":{},\"publishers\":{},\"subscriptions\":{}}}",
                json_pairs(&nodes),
                json_pairs(&topics),
                json_pairs(&pubs),
                json_pairs(&subs)
            ));
            std::process::exit(if found { 0 } else { 1 });
        }
        std::thread::sleep(Duration::from_millis(50));
    }
}

fn listen(o: HashMap<String, String>) -> Res<()> {
    let ctx = context(&o)?;
    let topic = o.get("topic").cloned().unwrap_or_else(|| fail("--topic T is required"));
    let count = num(&o, "count", 1.0) as usize;
    let timeout = num(&o, "timeout", 10.0);
    let node = ctx.create_node("pose_listener").build()?;
    let deadline = Instant::now() + Duration::from_secs_f64(timeout);
    let kind = o.get("type").map(String::as_str).unwrap_or("pose");
    let line = |event: &str, p: &hiroz_msgs::geometry_msgs::Pose, h: &hiroz_msgs::std_msgs::Header, extra: String| {
        let q = &p.orientation;
        out(format!(
            "{{\"event\":\"{event}\",\"x\":{:.9},\"y\":{:.9},\"yaw\":{:.9},\"frame_id\":{:?},\"stamp\":{:.6}{extra}}}",
            p.position.x,
            p.position.y,
            quat_yaw(q.x, q.y, q.z, q.w),
            h.frame_id,
            h.stamp.sec as f64 + h.stamp.nanosec as f64 * 1e-9
        ));
    };
    // one loop for either type: subscribe, say ready, print each message until count or the deadline (exit 1)
    macro_rules! receive {
        ($ty:ty, $print:expr) => {{
            let sub = node.create_sub::<$ty>(&topic).build()?;
            out(format!("{{\"event\":\"ready\",\"t\":{:.6}}}", now_s()));
            let mut n = 0;
            while n < count {
                let left = deadline.saturating_duration_since(Instant::now());
                if left.is_zero() {
                    std::process::exit(1);
                }
                if let Ok(m) = sub.recv_timeout(left) {
                    $print(&m);
                    n += 1;
                }
            }
        }};
    }
    match kind {
        "pose" => receive!(PoseStamped, |m: &PoseStamped| line("pose", &m.pose, &m.header, String::new())),
        "pose_cov" => receive!(PoseWithCovarianceStamped, |m: &PoseWithCovarianceStamped| {
            let cov: Vec<String> = m.pose.covariance.iter().map(|c| format!("{c:e}")).collect();
            line("pose_cov", &m.pose.pose, &m.header, format!(",\"covariance\":[{}]", cov.join(",")))
        }),
        other => fail(&format!("--type {other}: pose or pose_cov")),
    }
    Ok(())
}

fn main() {
    let (cmd, o) = args();
    let r = match cmd.as_str() {
        "robot" => robot(o),
        "graph" => graph(o),
        "listen" => listen(o),
        _ => fail("usage: swarm-ros2-robot robot|graph|listen --connect ENDPOINT ... (see the source's head)"),
    };
    if let Err(e) = r {
        fail(&e.to_string());
    }
}
