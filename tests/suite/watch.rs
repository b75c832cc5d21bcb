//! The watch's listing thread lists services again only when iceoryx2's service directory
//! changed (or every `FULL_LISTING_EVERY`): a full listing parses every service's static
//! config, and at every 200 ms it was a sixth of the recorder's CPU in an openvla demo. A
//! service that appears later is still found.

use crate::common;
use crate::logs;

use std::time::{Duration, Instant};

use common::{Env, HANG_GUARD};
use ipc_schemas::*;
use vigil::ipc::create_node;
use vigil::ipc::tap::open_publisher;
use vigil::ipc::watch::{Watch, DISCOVER_EVERY, FULL_LISTING_EVERY};

#[test]
fn a_watch_lists_again_only_when_a_service_appears() {
    let env = Env::new("watchlist");
    let node = create_node("watch-test", &logs::ipc_env(&env))
        .expect("node")
        .node;
    let name = |s| service_name(&env.prefix, "robot0", Some(Source::Base), s, None).expect("name");
    let _first =
        open_publisher(&node, Signal::Action, &name(Signal::Action), 1 << 10).expect("pub");
    let config = logs::ipc_env(&env).config().expect("config");
    let mut watch = Watch::new(&node, config, &env.prefix, Some("robot0"), "watch-test");
    let found = watch.discover().expect("discover");
    assert_eq!(found.len(), 1, "the service published before the watch");

    // Quiet: the listing thread's first pass lists once, then the directory does not change.
    let quiet = 10 * DISCOVER_EVERY;
    assert!(quiet < FULL_LISTING_EVERY);
    std::thread::sleep(2 * DISCOVER_EVERY);
    let (before, t) = (watch.full_listings(), Instant::now());
    while t.elapsed() < quiet {
        std::thread::sleep(DISCOVER_EVERY);
        assert!(watch.discover().expect("discover").is_empty());
    }
    let listed = watch.full_listings() - before;
    // One for a pass that a stalled machine stretched past FULL_LISTING_EVERY, at most.
    assert!(listed <= 1, "{listed} full listings while nothing changed");

    // A service that appears now is found by the next pass.
    let _late =
        open_publisher(&node, Signal::Monitor, &name(Signal::Monitor), 1 << 10).expect("pub");
    let t = Instant::now();
    loop {
        let added = watch.discover().expect("discover");
        if !added.is_empty() {
            assert_eq!(
                watch.infos[added]
                    .iter()
                    .map(|i| i.signal)
                    .collect::<Vec<_>>(),
                [Signal::Monitor]
            );
            break;
        }
        assert!(t.elapsed() < HANG_GUARD, "the new service was never listed");
        std::thread::sleep(Duration::from_millis(20));
    }
}
