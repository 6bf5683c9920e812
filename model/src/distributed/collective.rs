//! The all-reduce that data-parallel training needs, on transports burn 0.22 lacks for the CPU
//! (its `burn::tensor::distributed` reduces only on CUDA; Flex has no collectives and one device
//! id): replicas as threads in one process, and processes on several machines over TCP.
//!
//! Every rank ends up with bit-identical sums: the values are added in rank order,
//! `((b₀ + b₁) + b₂) + …`, in one place (each thread for itself from the same inputs; the root
//! of the TCP star for everyone), so replicas that apply them stay identical.

use std::io::{Read, Write};
use std::net::{TcpListener, TcpStream, ToSocketAddrs};
use std::sync::{Arc, Barrier, Mutex};
use std::time::{Duration, Instant};

#[derive(Debug, thiserror::Error)]
pub enum CollectiveError {
    #[error("rank {rank}: {what}")]
    Mismatch { rank: usize, what: String },
    #[error("collective transport: {0}")]
    Io(#[from] std::io::Error),
    #[error("{0}")]
    Setup(String),
}

/// A group of `world_size` ranks that sum buffers together.
pub trait Collective: Send + Sync {
    fn world_size(&self) -> usize;
    fn rank(&self) -> usize;
    /// Replaces `buf` by the element-wise sum of every rank's `buf` (all ranks call it with
    /// buffers of the same length, in the same order of calls).
    fn all_reduce_sum(&self, buf: &mut [f32]) -> Result<(), CollectiveError>;
}

/// One rank alone: the sum is the buffer itself.
pub struct Single;

impl Collective for Single {
    fn world_size(&self) -> usize {
        1
    }
    fn rank(&self) -> usize {
        0
    }
    fn all_reduce_sum(&self, _buf: &mut [f32]) -> Result<(), CollectiveError> {
        Ok(())
    }
}

struct ThreadGroup {
    slots: Mutex<Vec<Vec<f32>>>,
    barrier: Barrier,
}

/// Replicas as threads of one process: [`threads`] makes one handle per rank.
pub struct ThreadRank {
    rank: usize,
    group: Arc<ThreadGroup>,
}

/// `n` ranks sharing one in-process group.
pub fn threads(n: usize) -> Vec<ThreadRank> {
    let group = Arc::new(ThreadGroup {
        slots: Mutex::new(vec![Vec::new(); n]),
        barrier: Barrier::new(n),
    });
    (0..n)
        .map(|rank| ThreadRank {
            rank,
            group: group.clone(),
        })
        .collect()
}

impl Collective for ThreadRank {
    fn world_size(&self) -> usize {
        self.group.slots.lock().map_or(0, |s| s.len())
    }
    fn rank(&self) -> usize {
        self.rank
    }
    fn all_reduce_sum(&self, buf: &mut [f32]) -> Result<(), CollectiveError> {
        let lock = || {
            self.group
                .slots
                .lock()
                .map_err(|_| CollectiveError::Setup("a rank panicked mid-reduce".into()))
        };
        lock()?[self.rank] = buf.to_vec();
        self.group.barrier.wait();
        let result = {
            let slots = lock()?;
            match slots.iter().position(|s| s.len() != buf.len()) {
                Some(r) => Err(CollectiveError::Mismatch {
                    rank: r,
                    what: format!(
                        "{} values, rank {} has {}",
                        slots[r].len(),
                        self.rank,
                        buf.len()
                    ),
                }),
                None => {
                    buf.copy_from_slice(&slots[0]);
                    for s in &slots[1..] {
                        for (b, v) in buf.iter_mut().zip(s) {
                            *b += v;
                        }
                    }
                    Ok(())
                }
            }
        };
        // Nobody overwrites a slot before every rank has read them all.
        self.group.barrier.wait();
        result
    }
}

/// Processes on several machines: rank 0 listens on the master address, the others connect; each
/// reduce sends every buffer to rank 0, which sums in rank order and sends the sum back (a star:
/// simple, and exact across ranks).
pub struct TcpRank {
    rank: usize,
    world: usize,
    /// Rank 0: the stream of rank r at index r − 1. Others: the stream to rank 0.
    streams: Vec<Mutex<TcpStream>>,
}

const MAGIC: &[u8; 8] = b"wmunitdp";

fn write_u64(s: &mut TcpStream, v: u64) -> std::io::Result<()> {
    s.write_all(&v.to_le_bytes())
}

fn read_u64(s: &mut TcpStream) -> std::io::Result<u64> {
    let mut b = [0u8; 8];
    s.read_exact(&mut b)?;
    Ok(u64::from_le_bytes(b))
}

fn write_floats(s: &mut TcpStream, v: &[f32]) -> std::io::Result<()> {
    write_u64(s, v.len() as u64)?;
    let bytes: Vec<u8> = v.iter().flat_map(|x| x.to_le_bytes()).collect();
    s.write_all(&bytes)
}

/// Reads a buffer that must hold `expected` values (checked before anything is allocated).
fn read_floats(s: &mut TcpStream, out: &mut Vec<f32>, expected: usize) -> std::io::Result<()> {
    let n = read_u64(s)?;
    if n != expected as u64 {
        return Err(std::io::Error::new(
            std::io::ErrorKind::InvalidData,
            format!("a peer sent {n} values where {expected} were due"),
        ));
    }
    let mut bytes = vec![0u8; expected * 4];
    s.read_exact(&mut bytes)?;
    out.clear();
    out.extend(
        bytes
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])),
    );
    Ok(())
}

impl TcpRank {
    /// Joins the group: rank 0 listens on `master` and waits (up to `timeout`) for the other
    /// `world − 1` ranks; every other rank connects to it (retrying until `timeout`). `config`
    /// is a hash of what must agree across ranks (model, batch, seed, data); a rank that differs,
    /// a duplicate or out-of-range rank, or another world size is refused, naming the rank.
    pub fn join(
        world: usize,
        rank: usize,
        master: &str,
        config: u64,
        timeout: Duration,
    ) -> Result<TcpRank, CollectiveError> {
        if world == 0 || rank >= world {
            return Err(CollectiveError::Setup(format!(
                "rank {rank} of a world of {world}: expected 0 <= rank < world"
            )));
        }
        let deadline = Instant::now() + timeout;
        if rank == 0 {
            // Rank 0 listens on every interface at the master's port: the master's name may not
            // resolve yet where it runs (a pod whose DNS record comes with it).
            let port = master
                .rsplit_once(':')
                .and_then(|(_, p)| p.parse::<u16>().ok())
                .ok_or_else(|| {
                    CollectiveError::Setup(format!("master `{master}`: expected host:port"))
                })?;
            // Both address families where the host has IPv6, IPv4 alone otherwise.
            let listener = TcpListener::bind(("::", port))
                .or_else(|_| TcpListener::bind(("0.0.0.0", port)))?;
            let rank = Self::accept(listener, world, config, deadline)?;
            rank.set_timeouts(timeout)?;
            Ok(rank)
        } else {
            // Every address the name has (IPv6 first, say), each for a second.
            let connect = || -> std::io::Result<TcpStream> {
                let mut last =
                    std::io::Error::new(std::io::ErrorKind::NotFound, "resolves to nothing");
                for addr in master.to_socket_addrs()? {
                    match TcpStream::connect_timeout(&addr, Duration::from_secs(1)) {
                        Ok(s) => return Ok(s),
                        Err(e) => last = e,
                    }
                }
                Err(last)
            };
            let mut s = loop {
                match connect() {
                    Ok(s) => break s,
                    Err(e) if Instant::now() >= deadline => {
                        return Err(CollectiveError::Setup(format!(
                            "rank {rank}: cannot reach the master {master}: {e}"
                        )));
                    }
                    Err(_) => std::thread::sleep(Duration::from_millis(200)),
                }
            };
            s.set_nodelay(true)?;
            s.write_all(MAGIC)?;
            for v in [world as u64, rank as u64, config] {
                write_u64(&mut s, v)?;
            }
            // The master's verdict: 0 accepted, else the length of its reason.
            let n = read_u64(&mut s)? as usize;
            if n > 0 {
                let mut why = vec![0u8; n.min(4096)];
                s.read_exact(&mut why)?;
                return Err(CollectiveError::Mismatch {
                    rank,
                    what: String::from_utf8_lossy(&why).into_owned(),
                });
            }
            let joined = TcpRank {
                rank,
                world,
                streams: vec![Mutex::new(s)],
            };
            joined.set_timeouts(timeout)?;
            Ok(joined)
        }
    }

    /// Rank 0 on a listener already bound (tests bind port 0 first).
    pub fn accept(
        listener: TcpListener,
        world: usize,
        config: u64,
        deadline: Instant,
    ) -> Result<TcpRank, CollectiveError> {
        listener.set_nonblocking(true)?;
        let mut peers: Vec<Option<TcpStream>> = (1..world).map(|_| None).collect();
        while peers.iter().any(Option::is_none) {
            let mut s = match listener.accept() {
                Ok((s, _)) => s,
                Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {
                    if Instant::now() >= deadline {
                        let missing: Vec<String> = peers
                            .iter()
                            .enumerate()
                            .filter(|(_, p)| p.is_none())
                            .map(|(i, _)| (i + 1).to_string())
                            .collect();
                        return Err(CollectiveError::Setup(format!(
                            "ranks {} never joined",
                            missing.join(", ")
                        )));
                    }
                    std::thread::sleep(Duration::from_millis(20));
                    continue;
                }
                Err(e) => return Err(e.into()),
            };
            // A connection that is not a rank (a probe, a scanner) must not stop the others.
            let handshake = |s: &mut TcpStream| -> std::io::Result<Option<(u64, u64, u64)>> {
                s.set_nonblocking(false)?;
                s.set_nodelay(true)?;
                s.set_read_timeout(Some(Duration::from_secs(10)))?;
                let mut magic = [0u8; 8];
                s.read_exact(&mut magic)?;
                if &magic != MAGIC {
                    return Ok(None);
                }
                Ok(Some((read_u64(s)?, read_u64(s)?, read_u64(s)?)))
            };
            let (w, r, c) = match handshake(&mut s) {
                Ok(Some(v)) => v,
                Ok(None) | Err(_) => continue,
            };
            let refuse = if w as usize != world {
                Some(format!("world size {w}, the master's is {world}"))
            } else if r == 0 || r as usize >= world {
                Some(format!("rank {r} is not in 1..{world}"))
            } else if peers[r as usize - 1].is_some() {
                Some(format!("rank {r} joined twice"))
            } else if c != config {
                Some(format!(
                    "its configuration (hash {c:016x}) differs from the master's ({config:016x}): \
                     every rank must run the same model, batch, seed and data"
                ))
            } else {
                None
            };
            match refuse {
                Some(why) => {
                    write_u64(&mut s, why.len() as u64)?;
                    s.write_all(why.as_bytes())?;
                    return Err(CollectiveError::Mismatch {
                        rank: r as usize,
                        what: why,
                    });
                }
                None => {
                    write_u64(&mut s, 0)?;
                    peers[r as usize - 1] = Some(s);
                }
            }
        }
        Ok(TcpRank {
            rank: 0,
            world,
            streams: peers.into_iter().flatten().map(Mutex::new).collect(),
        })
    }
}

fn lock(m: &Mutex<TcpStream>) -> Result<std::sync::MutexGuard<'_, TcpStream>, CollectiveError> {
    m.lock()
        .map_err(|_| CollectiveError::Setup("a reduce panicked".into()))
}

impl TcpRank {
    /// After the rendezvous: a rank that sends nothing for `timeout` is taken as lost (a reduce
    /// waits at most that long for the slowest rank's step).
    fn set_timeouts(&self, timeout: Duration) -> Result<(), CollectiveError> {
        for m in &self.streams {
            let s = lock(m)?;
            s.set_read_timeout(Some(timeout))?;
            s.set_write_timeout(Some(timeout))?;
        }
        Ok(())
    }
}

impl Collective for TcpRank {
    fn world_size(&self) -> usize {
        self.world
    }
    fn rank(&self) -> usize {
        self.rank
    }
    fn all_reduce_sum(&self, buf: &mut [f32]) -> Result<(), CollectiveError> {
        if self.rank == 0 {
            let mut incoming = Vec::new();
            for (i, m) in self.streams.iter().enumerate() {
                read_floats(&mut *lock(m)?, &mut incoming, buf.len()).map_err(|e| {
                    CollectiveError::Mismatch {
                        rank: i + 1,
                        what: e.to_string(),
                    }
                })?;
                for (b, v) in buf.iter_mut().zip(&incoming) {
                    *b += v;
                }
            }
            for m in &self.streams {
                write_floats(&mut *lock(m)?, buf)?;
            }
        } else {
            let mut s = lock(&self.streams[0])?;
            write_floats(&mut s, buf)?;
            let mut sum = Vec::new();
            read_floats(&mut s, &mut sum, buf.len()).map_err(|e| CollectiveError::Mismatch {
                rank: 0,
                what: e.to_string(),
            })?;
            buf.copy_from_slice(&sum);
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn data(rank: usize) -> Vec<f32> {
        (0..1000)
            .map(|i| ((i * 7 + rank * 13) as f32 * 0.37).sin() * 10f32.powi(rank as i32 % 3))
            .collect()
    }

    /// The sum in rank order, as every transport must give it.
    fn expected(world: usize) -> Vec<f32> {
        let mut sum = data(0);
        for r in 1..world {
            for (s, v) in sum.iter_mut().zip(data(r)) {
                *s += v;
            }
        }
        sum
    }

    #[test]
    fn threads_sum_in_rank_order_bit_for_bit() {
        let ranks = threads(3);
        let out: Vec<Vec<f32>> = std::thread::scope(|s| {
            let handles: Vec<_> = ranks
                .iter()
                .map(|r| {
                    s.spawn(move || {
                        let mut buf = data(r.rank());
                        // Two rounds in a row: the slots are not overwritten early.
                        r.all_reduce_sum(&mut buf).unwrap();
                        let mut again = data(r.rank());
                        r.all_reduce_sum(&mut again).unwrap();
                        assert_eq!(again, buf);
                        buf
                    })
                })
                .collect();
            handles.into_iter().map(|h| h.join().unwrap()).collect()
        });
        let want = expected(3);
        for o in &out {
            assert_eq!(o, &want);
        }
    }

    #[test]
    fn the_tcp_star_gives_every_rank_the_same_sum_and_refuses_a_mismatch() {
        let listener = TcpListener::bind("127.0.0.1:0").unwrap();
        let addr = listener.local_addr().unwrap().to_string();
        let deadline = Instant::now() + Duration::from_secs(20);
        let out: Vec<Vec<f32>> = std::thread::scope(|s| {
            let root = s.spawn(move || {
                let r = TcpRank::accept(listener, 3, 42, deadline).unwrap();
                let mut buf = data(0);
                r.all_reduce_sum(&mut buf).unwrap();
                buf
            });
            // Connections that are not ranks (one closes at once, one sends garbage) are
            // skipped, not fatal.
            drop(TcpStream::connect(&addr).unwrap());
            let mut junk = TcpStream::connect(&addr).unwrap();
            junk.write_all(b"GET / HTTP/1.1\r\n\r\n").unwrap();
            let others: Vec<_> = (1..3)
                .map(|rank| {
                    let addr = addr.clone();
                    s.spawn(move || {
                        let r = TcpRank::join(3, rank, &addr, 42, Duration::from_secs(20)).unwrap();
                        let mut buf = data(rank);
                        r.all_reduce_sum(&mut buf).unwrap();
                        buf
                    })
                })
                .collect();
            let mut v = vec![root.join().unwrap()];
            v.extend(others.into_iter().map(|h| h.join().unwrap()));
            v
        });
        let want = expected(3);
        for o in &out {
            assert_eq!(o, &want);
        }
        // A rank started with another configuration is refused, and says why.
        let listener = TcpListener::bind("127.0.0.1:0").unwrap();
        let addr = listener.local_addr().unwrap().to_string();
        std::thread::scope(|s| {
            let root = s.spawn(move || TcpRank::accept(listener, 2, 1, deadline));
            let other = TcpRank::join(2, 1, &addr, 2, Duration::from_secs(20));
            let e = other.err().unwrap().to_string();
            assert!(e.contains("differs from the master's"), "{e}");
            assert!(root.join().unwrap().is_err());
        });
        assert!(TcpRank::join(2, 2, "127.0.0.1:1", 0, Duration::from_secs(1)).is_err());
    }
}
