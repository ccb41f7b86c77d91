//! Who this rank is and where the job's store is, read from the environment of the launcher
//! that started the process: torchrun-style variables, Slurm, or a Kubernetes indexed Job.

use crate::CollectiveError;

/// The default store port when the environment names none (torchrun's).
pub const DEFAULT_PORT: u16 = 29500;

#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Rendezvous {
    pub rank: usize,
    pub world_size: usize,
    /// Rank among the processes of this machine (picks the GPU and the CPU share).
    pub local_rank: usize,
    /// Host and port of rank 0's store.
    pub master_addr: String,
    pub master_port: u16,
    /// Which convention supplied the values: `torchrun`, `slurm` or `kubernetes`.
    pub origin: &'static str,
}

fn parse<T: std::str::FromStr>(name: &str, value: String) -> Result<T, CollectiveError> {
    value.trim().parse().map_err(|_| CollectiveError::Rendezvous(format!("{name}={value:?} is not a valid number")))
}

impl Rendezvous {
    /// A single process: no peers.
    pub fn single() -> Self {
        Rendezvous {
            rank: 0,
            world_size: 1,
            local_rank: 0,
            master_addr: "127.0.0.1".into(),
            master_port: DEFAULT_PORT,
            origin: "single",
        }
    }

    /// From this process's environment; `None` when it names no rendezvous.
    pub fn from_env() -> Result<Option<Self>, CollectiveError> {
        Self::from_vars(|name| std::env::var(name).ok())
    }

    /// From the variables `get` returns. `RANK`/`WORLD_SIZE` take precedence over Slurm's and
    /// Kubernetes' own, so a launcher can always say exactly what it means.
    pub fn from_vars(get: impl Fn(&str) -> Option<String>) -> Result<Option<Self>, CollectiveError> {
        let need = |name: &str| {
            get(name).ok_or_else(|| CollectiveError::Rendezvous(format!("{name} is not set (needed with the others)")))
        };
        let port = |default: u16| get("MASTER_PORT").map_or(Ok(default), |p| parse("MASTER_PORT", p));
        let checked = |r: Rendezvous| {
            if r.world_size == 0 || r.rank >= r.world_size {
                return Err(CollectiveError::Rendezvous(format!(
                    "rank {} of world size {} (from {})",
                    r.rank, r.world_size, r.origin
                )));
            }
            Ok(Some(r))
        };
        if let Some(rank) = get("RANK") {
            return checked(Rendezvous {
                rank: parse("RANK", rank)?,
                world_size: parse("WORLD_SIZE", need("WORLD_SIZE")?)?,
                local_rank: get("LOCAL_RANK").map_or(Ok(0), |v| parse("LOCAL_RANK", v))?,
                master_addr: get("MASTER_ADDR").unwrap_or_else(|| "127.0.0.1".into()),
                master_port: port(DEFAULT_PORT)?,
                origin: "torchrun",
            });
        }
        if let Some(rank) = get("SLURM_PROCID") {
            let master_addr = match get("MASTER_ADDR") {
                Some(addr) => addr,
                None => first_host(&need("SLURM_JOB_NODELIST").or_else(|_| need("SLURM_NODELIST"))?)?,
            };
            return checked(Rendezvous {
                rank: parse("SLURM_PROCID", rank)?,
                world_size: parse("SLURM_NTASKS", need("SLURM_NTASKS")?)?,
                local_rank: get("SLURM_LOCALID").map_or(Ok(0), |v| parse("SLURM_LOCALID", v))?,
                master_addr,
                master_port: port(DEFAULT_PORT)?,
                origin: "slurm",
            });
        }
        if let Some(index) = get("JOB_COMPLETION_INDEX") {
            // An indexed Job with a headless Service: pod `<job>-<index>` resolves as
            // `<job>-<index>.<service>`, so rank 0 is `<job>-0.<service>`.
            let service = need("SCENEMOTION_HEADLESS_SERVICE")?;
            let hostname = need("HOSTNAME")?;
            let job = hostname.strip_suffix(&format!("-{index}")).ok_or_else(|| {
                CollectiveError::Rendezvous(format!("HOSTNAME {hostname:?} does not end in -{index}"))
            })?;
            return checked(Rendezvous {
                rank: parse("JOB_COMPLETION_INDEX", index)?,
                world_size: parse("WORLD_SIZE", need("WORLD_SIZE")?)?,
                local_rank: 0,
                master_addr: get("MASTER_ADDR").unwrap_or_else(|| format!("{job}-0.{service}")),
                master_port: port(DEFAULT_PORT)?,
                origin: "kubernetes",
            });
        }
        Ok(None)
    }
}

/// A port for a listener that another process binds later (a store, a metrics endpoint): free
/// on every address now, and outside the range the kernel hands out for `bind(0)` and
/// `connect`. A port asked of the kernel and released is soon handed to some other socket (a
/// rank's own data listener, any outgoing connection) before the listener binds it; one
/// outside that range is taken only by a deliberate bind. Successive calls in one process
/// return different ports.
pub fn free_fixed_port() -> std::io::Result<u16> {
    use std::sync::atomic::{AtomicU32, Ordering};
    static CALLS: AtomicU32 = AtomicU32::new(0);
    let (low, high) = ephemeral_range();
    // The larger of the two stretches of non-privileged ports beside the kernel's range.
    let (below, above) = (low.saturating_sub(1024), 65535 - high);
    let (first, count) = if below >= above { (1024, below) } else { (high + 1, above) };
    if count == 0 {
        return Err(std::io::Error::other(format!("no port outside the kernel's range {low}-{high}")));
    }
    // Concurrent processes start apart; calls within one walk on from there.
    static START: std::sync::OnceLock<u32> = std::sync::OnceLock::new();
    let start = *START.get_or_init(|| {
        let nanos = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.subsec_nanos());
        std::process::id().wrapping_mul(7919) ^ nanos
    });
    for _ in 0..count.min(4096) {
        let step = u64::from(CALLS.fetch_add(1, Ordering::Relaxed)) * 37;
        let offset = ((u64::from(start) + step) % u64::from(count)) as u32;
        let port = (first + offset) as u16;
        if std::net::TcpListener::bind(("0.0.0.0", port)).is_ok() {
            return Ok(port);
        }
    }
    Err(std::io::Error::new(
        std::io::ErrorKind::AddrInUse,
        format!("every port tried in {first}-{} is in use", first + count - 1),
    ))
}

/// The kernel's range of ephemeral ports (Linux's default where it cannot be read).
fn ephemeral_range() -> (u32, u32) {
    let read = std::fs::read_to_string("/proc/sys/net/ipv4/ip_local_port_range").ok();
    let parsed = read.and_then(|text| {
        let mut bounds = text.split_whitespace().map(|b| b.parse::<u32>().ok());
        Some((bounds.next()??, bounds.next()??))
    });
    parsed.filter(|(low, high)| low <= high && *high <= 65535).unwrap_or((32768, 60999))
}

/// The first host of a Slurm node list: `gpu[03-05,07],cpu1` gives `gpu03`.
pub fn first_host(nodelist: &str) -> Result<String, CollectiveError> {
    let bad = || CollectiveError::Rendezvous(format!("cannot read the Slurm node list {nodelist:?}"));
    let first = nodelist.trim();
    let Some(open) = first.find('[') else {
        return first.split(',').next().filter(|h| !h.is_empty()).map(str::to_string).ok_or_else(bad);
    };
    if first[..open].contains(',') {
        return Ok(first[..open].split(',').next().ok_or_else(bad)?.to_string());
    }
    let close = first[open..].find(']').ok_or_else(bad)? + open;
    let range = first[open + 1..close].split(',').next().ok_or_else(bad)?;
    let start = range.split('-').next().filter(|s| !s.is_empty()).ok_or_else(bad)?;
    Ok(format!("{}{start}", &first[..open]))
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::HashMap;

    fn from(vars: &[(&str, &str)]) -> Result<Option<Rendezvous>, CollectiveError> {
        let map: HashMap<String, String> = vars.iter().map(|(k, v)| (k.to_string(), v.to_string())).collect();
        Rendezvous::from_vars(|name| map.get(name).cloned())
    }

    #[test]
    fn store_ports_lie_outside_the_kernels_range_and_differ_between_calls() {
        let (low, high) = ephemeral_range();
        let ports: Vec<u16> = (0..50).map(|_| free_fixed_port().unwrap()).collect();
        assert!(ports.iter().all(|&p| p >= 1024 && !(low..=high).contains(&u32::from(p))), "{ports:?}");
        let distinct: std::collections::HashSet<u16> = ports.iter().copied().collect();
        assert_eq!(distinct.len(), ports.len(), "{ports:?}");
    }

    #[test]
    fn torchrun_variables() {
        let r = from(&[
            ("RANK", "2"),
            ("WORLD_SIZE", "4"),
            ("LOCAL_RANK", "0"),
            ("MASTER_ADDR", "n1"),
            ("MASTER_PORT", "4000"),
        ])
        .unwrap()
        .unwrap();
        assert_eq!((r.rank, r.world_size, r.local_rank, r.master_addr.as_str(), r.master_port), (2, 4, 0, "n1", 4000));
        assert!(from(&[("RANK", "4"), ("WORLD_SIZE", "4")]).is_err());
        assert!(from(&[("RANK", "x"), ("WORLD_SIZE", "4")]).is_err());
        assert_eq!(from(&[]).unwrap(), None);
    }

    #[test]
    fn slurm_variables_and_node_lists() {
        let r = from(&[
            ("SLURM_PROCID", "5"),
            ("SLURM_NTASKS", "8"),
            ("SLURM_LOCALID", "1"),
            ("SLURM_JOB_NODELIST", "gpu[03-04]"),
        ])
        .unwrap()
        .unwrap();
        assert_eq!((r.rank, r.world_size, r.local_rank, r.master_addr.as_str(), r.origin), (5, 8, 1, "gpu03", "slurm"));
        assert_eq!(first_host("node7").unwrap(), "node7");
        assert_eq!(first_host("a1,b[1-2]").unwrap(), "a1");
        assert_eq!(first_host("gpu[10,12-14],cpu1").unwrap(), "gpu10");
        assert!(first_host("gpu[").is_err());
    }

    #[test]
    fn kubernetes_indexed_job() {
        let r = from(&[
            ("JOB_COMPLETION_INDEX", "3"),
            ("WORLD_SIZE", "4"),
            ("HOSTNAME", "train-3"),
            ("SCENEMOTION_HEADLESS_SERVICE", "train-peers"),
        ])
        .unwrap()
        .unwrap();
        assert_eq!((r.rank, r.master_addr.as_str(), r.origin), (3, "train-0.train-peers", "kubernetes"));
    }
}
