//! What a shared-memory job leaves in `/dev/shm`: nothing once its ranks have joined, and a
//! new session removes what a session that died while joining left behind. (Its own test
//! binary: no other job of this process may be joining meanwhile.)

use std::time::Duration;

use scenemotion_collective::{Collective, Links, Options, Rendezvous, Transport};

/// Files in `/dev/shm` that hold a segment created by process `pid`.
fn segments_of(pid: u32) -> Vec<std::path::PathBuf> {
    std::fs::read_dir("/dev/shm")
        .unwrap()
        .flatten()
        .map(|e| e.path())
        .filter(|p| {
            let header = std::fs::read(p).ok().filter(|b| b.len() >= 40);
            header.is_some_and(|b| {
                &b[..8] == b"SMSHM001" && u64::from_le_bytes(b[32..40].try_into().unwrap()) == u64::from(pid)
            })
        })
        .collect()
}

#[test]
fn a_job_leaves_no_segment_and_removes_those_of_dead_sessions() {
    use std::os::unix::fs::PermissionsExt;
    // A segment whose creator is gone, as a session that died while joining leaves it.
    let mut gone = std::process::Command::new("true").spawn().unwrap();
    let dead = gone.id();
    gone.wait().unwrap();
    let stale = std::path::Path::new("/dev/shm").join(format!("scenemotion-stale-{}", std::process::id()));
    let mut header = vec![0u8; 4096];
    header[..8].copy_from_slice(b"SMSHM001");
    header[32..40].copy_from_slice(&u64::from(dead).to_le_bytes());
    std::fs::write(&stale, &header).unwrap();
    std::fs::set_permissions(&stale, std::fs::Permissions::from_mode(0o600)).unwrap();

    let port = scenemotion_collective::free_fixed_port().unwrap();
    let ranks: Vec<_> = (0..2)
        .map(|rank| {
            std::thread::spawn(move || {
                let rv = Rendezvous {
                    rank,
                    world_size: 2,
                    local_rank: rank,
                    master_addr: "127.0.0.1".into(),
                    master_port: port,
                    origin: "test",
                };
                let options = Options {
                    transport: Transport::Shm,
                    bind_host: "127.0.0.1".into(),
                    timeout: Duration::from_secs(5),
                    ..Options::new("segments")
                };
                let c = Collective::connect(&rv, options).unwrap();
                assert_eq!(c.links, Links::Shm);
                let sum = c.all_reduce_sum(vec![rank as f32; 100]).wait().unwrap();
                // Joined (both ranks took part): the segment is mapped and no longer has a name.
                let left = segments_of(std::process::id());
                (left, sum)
            })
        })
        .collect();
    for r in ranks {
        let (left, sum) = r.join().unwrap();
        assert!(left.is_empty(), "segments still named after the join: {left:?}");
        assert_eq!(sum, vec![1.0; 100]);
    }
    assert!(!stale.exists(), "the dead session's segment was not removed");
}
