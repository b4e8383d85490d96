//! A Zenoh client of the arena written in Rust, to show that the documented keys and payloads
//! are readable without the Python package: it subscribes to
//! `arena/<arena>/vehicle/*/telemetry` as a user of the arena's state directory, decodes each
//! MessagePack payload and prints one line per message:
//!
//!     <key> id=<id> phase=<phase> z=<z>
//!
//! Usage: arena-listener ENDPOINT ARENA USER PASSWORD COUNT
use rmpv::Value;

fn field<'a>(map: &'a [(Value, Value)], name: &str) -> Option<&'a Value> {
    map.iter().find(|(k, _)| k.as_str() == Some(name)).map(|(_, v)| v)
}

#[tokio::main]
async fn main() {
    let args: Vec<String> = std::env::args().collect();
    if args.len() != 6 {
        eprintln!("usage: arena-listener ENDPOINT ARENA USER PASSWORD COUNT");
        std::process::exit(2);
    }
    let (endpoint, arena, user, password) = (&args[1], &args[2], &args[3], &args[4]);
    let count: usize = args[5].parse().expect("COUNT: a number");
    let mut config = zenoh::Config::default();
    let set = |c: &mut zenoh::Config, key: &str, value: String| {
        c.insert_json5(key, &value).unwrap_or_else(|e| panic!("{key}: {e}"));
    };
    set(&mut config, "mode", "\"client\"".into());
    set(&mut config, "connect/endpoints", format!("[\"{endpoint}\"]"));
    set(&mut config, "scouting/multicast/enabled", "false".into());
    set(&mut config, "transport/auth/usrpwd/user", format!("\"{user}\""));
    set(&mut config, "transport/auth/usrpwd/password", format!("\"{password}\""));
    let session = zenoh::open(config).await.expect("no router admits us");
    let key = format!("arena/{arena}/vehicle/*/telemetry");
    let sub = session.declare_subscriber(&key).await.expect("subscriber");
    for _ in 0..count {
        let sample = sub.recv_async().await.expect("the session closed");
        let bytes = sample.payload().to_bytes();
        let value = rmpv::decode::read_value(&mut &bytes[..]).expect("a MessagePack payload");
        let map = value.as_map().expect("a Telemetry map");
        let id = field(map, "id").and_then(Value::as_str).unwrap_or("?");
        let phase = field(map, "phase").and_then(Value::as_str).unwrap_or("?");
        let z = field(map, "z").and_then(Value::as_f64).unwrap_or(f64::NAN);
        println!("{} id={id} phase={phase} z={z:.3}", sample.key_expr());
    }
    session.close().await.expect("close");
}
