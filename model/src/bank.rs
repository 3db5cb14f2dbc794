//! Memory-bank files (paper Eq. memory_entry): one append-only file per bank.
//!
//! ```text
//! header : "UNIMPABK" | version u32 | json_len u32 | json (BankHeader) | fnv1a64(json) u64
//! record : "ENTR" | payload_len u32 | flags u8 | payload | fnv1a64(tag .. payload) u64
//! payload: episode u64 | t u32 | k_v [V, d_m] | u_v [V, T_v, d_m] | k_a [d_m] | u_a [M, d_m] | chunk [K, D]
//! ```
//!
//! All numbers little-endian, values f32; `chunk` is the executed action
//! chunk A_t in raw (robot) units, for the nearest-neighbour-copy variant.
//! An append writes its records in one `write` and `fsync`s before it
//! returns; its last record carries the commit flag. Crash safety: a record
//! cut short at the end of the file (a process killed mid-append) and any
//! records after the last commit are not acknowledged entries, so the loader
//! drops them (and says so) and the next append truncates them away; a
//! complete record whose checksum fails, a bad header or a foreign file is
//! refused with the offset and the reason.

use crate::fnv1a;
use crate::retrieval::{KeyIndex, Mode, Rows};
use anyhow::{bail, Context};
use serde::{Deserialize, Serialize};
use std::io::{Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

pub const MAGIC: &[u8; 8] = b"UNIMPABK";
pub const VERSION: u32 = 1;
const TAG: &[u8; 4] = b"ENTR";
const COMMIT: u8 = 1;
/// tag + payload_len + flags, and the trailing checksum.
const RECORD_OVERHEAD: usize = 4 + 4 + 1 + 8;

/// Sizes of one entry.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BankLayout {
    pub views: usize,
    pub d_m: usize,
    pub visual_tokens: usize,
    pub history: usize,
    pub chunk: usize,
    pub action_dim: usize,
}

impl BankLayout {
    pub fn from_config(c: &crate::memory::MemoryConfig) -> Self {
        Self {
            views: c.views,
            d_m: c.d_m,
            visual_tokens: c.visual_tokens(),
            history: c.history,
            chunk: c.chunk,
            action_dim: c.action_dim,
        }
    }

    pub fn value_v_len(&self) -> usize {
        self.visual_tokens * self.d_m
    }

    pub fn value_a_len(&self) -> usize {
        self.history * self.d_m
    }

    pub fn chunk_len(&self) -> usize {
        self.chunk * self.action_dim
    }

    /// f32 values per entry after episode and t.
    fn floats(&self) -> usize {
        self.views * (self.d_m + self.value_v_len()) + self.d_m + self.value_a_len() + self.chunk_len()
    }

    pub fn payload_len(&self) -> usize {
        8 + 4 + 4 * self.floats()
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BankHeader {
    pub format: String,
    pub version: u32,
    pub layout: BankLayout,
    /// Id of the frozen memory encoders that made the entries.
    pub encoders: String,
    /// Names of the views, in entry order.
    pub views: Vec<String>,
}

/// One memory entry M_{e,t}. In a loaded [`Bank`] an entry's visual values `u_v` are
/// held once, in the bank's per-view value stores ([`Bank::value`],
/// [`Bank::entry_values_v`]), so its `values_v` is empty. In a bank loaded with
/// [`Bank::open_action_side`] an entry keeps only its episode, `t` and chunk: its action
/// key is in the index and its value `u_a` in the bank's value store, and its visual side
/// is not held.
#[derive(Debug, Clone, PartialEq)]
pub struct Entry {
    pub episode: u64,
    pub t: u32,
    /// `[V, d_m]` unit visual keys.
    pub keys_v: Vec<f32>,
    /// `[V, T_v, d_m]`.
    pub values_v: Vec<f32>,
    pub key_a: Vec<f32>,
    /// `[M, d_m]`.
    pub value_a: Vec<f32>,
    /// `[K, D]` raw actions A_t.
    pub chunk: Vec<f32>,
}

impl Entry {
    fn check(&self, l: &BankLayout) -> anyhow::Result<()> {
        let parts = [
            ("keys_v", self.keys_v.len(), l.views * l.d_m),
            ("values_v", self.values_v.len(), l.views * l.value_v_len()),
            ("key_a", self.key_a.len(), l.d_m),
            ("value_a", self.value_a.len(), l.value_a_len()),
            ("chunk", self.chunk.len(), l.chunk_len()),
        ];
        for (name, got, want) in parts {
            if got != want {
                bail!("entry (episode {}, t {}): '{name}' has {got} values, the bank layout {want}", self.episode, self.t);
            }
        }
        let all = [&self.keys_v, &self.values_v, &self.key_a, &self.value_a, &self.chunk];
        if all.iter().any(|v| v.iter().any(|x| !x.is_finite())) {
            bail!("entry (episode {}, t {}): non-finite value; not stored", self.episode, self.t);
        }
        Ok(())
    }

    fn encode(&self, flags: u8, out: &mut Vec<u8>) {
        let start = out.len();
        out.extend_from_slice(TAG);
        let len =
            8 + 4 + 4 * (self.keys_v.len() + self.values_v.len() + self.key_a.len() + self.value_a.len() + self.chunk.len());
        out.extend_from_slice(&(len as u32).to_le_bytes());
        out.push(flags);
        out.extend_from_slice(&self.episode.to_le_bytes());
        out.extend_from_slice(&self.t.to_le_bytes());
        for v in [&self.keys_v, &self.values_v, &self.key_a, &self.value_a, &self.chunk] {
            for x in v.iter() {
                out.extend_from_slice(&x.to_le_bytes());
            }
        }
        let h = fnv1a(crate::FNV_OFFSET, &out[start..]);
        out.extend_from_slice(&h.to_le_bytes());
    }

    /// Decodes one verified payload; with `side == Side::Action` the visual keys and
    /// values are skipped (left empty), not decoded.
    fn decode(p: &[u8], l: &BankLayout, side: Side) -> Self {
        let episode = u64::from_le_bytes(p[0..8].try_into().unwrap_or_default());
        let t = u32::from_le_bytes(p[8..12].try_into().unwrap_or_default());
        let mut off = 12;
        let mut take = |n: usize, keep: bool| -> Vec<f32> {
            let v = if keep {
                p[off..off + 4 * n].chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect()
            } else {
                Vec::new()
            };
            off += 4 * n;
            v
        };
        let visual = side == Side::Full;
        let keys_v = take(l.views * l.d_m, visual);
        let values_v = take(l.views * l.value_v_len(), visual);
        let key_a = take(l.d_m, true);
        let value_a = take(l.value_a_len(), true);
        let chunk = take(l.chunk_len(), true);
        Self { episode, t, keys_v, values_v, key_a, value_a, chunk }
    }
}

/// What [`Bank::open`] found beyond the acknowledged entries.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Recovery {
    /// Bytes of a record cut short at the end of the file.
    pub torn_bytes: usize,
    /// Complete records after the last commit (an append that did not finish).
    pub uncommitted: usize,
}

/// A loaded bank: entries, with one key index per visual view and one for actions.
pub struct Bank {
    pub path: PathBuf,
    pub header: BankHeader,
    pub entries: Vec<Entry>,
    pub recovery: Recovery,
    visual: Vec<KeyIndex>,
    action: KeyIndex,
    /// `u_a` of every entry, `[len, M d_m]`.
    values_a: Rows,
    /// `u_v` of every entry, one store per view, `[len, T_v d_m]`.
    values_v: Vec<Rows>,
    /// What is kept of each entry (a bank loaded with `Side::Action` has no visual index).
    side: Side,
    /// File length covered by acknowledged entries.
    committed_len: u64,
}

/// Which bank direction a query addresses.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Direction {
    /// Visual-Action bank, view `v`: visual key -> visual value u_v.
    Visual(usize),
    /// Action-Visual bank: action key -> action value u_a.
    Action,
}

/// What a loaded [`Bank`] keeps of each entry.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Side {
    /// Everything: both directions' keys and values (training, the visual memory).
    Full,
    /// The action side only (the action key in the index, the value u_a in the value
    /// store, the chunk in the entry, each held once): what the action prior reads. The visual keys and values, most of a full bank's bytes (92% of an
    /// entry at the small preset), are verified on load but not kept ([`Bank::open_action_side`]).
    Action,
}

fn header_bytes(h: &BankHeader) -> anyhow::Result<Vec<u8>> {
    let json = serde_json::to_vec(h)?;
    let mut out = Vec::with_capacity(json.len() + 24);
    out.extend_from_slice(MAGIC);
    out.extend_from_slice(&VERSION.to_le_bytes());
    out.extend_from_slice(&(json.len() as u32).to_le_bytes());
    out.extend_from_slice(&json);
    out.extend_from_slice(&fnv1a(crate::FNV_OFFSET, &json).to_le_bytes());
    Ok(out)
}

/// What a pass over a bank file found: its header, the length covered by
/// acknowledged entries, and what lay beyond them.
struct Scan {
    header: BankHeader,
    committed_len: u64,
    recovery: Recovery,
}

/// Reads and verifies only the header of a bank file (its layout, encoders and views), not
/// its records: a check before a slow open.
pub fn read_header(path: &Path) -> anyhow::Result<BankHeader> {
    let p = path.display().to_string();
    let mut f = std::fs::File::open(path).with_context(|| format!("bank {p}"))?;
    Ok(read_header_from(&p, &mut f)?.0)
}

/// Reads and verifies the header at the start of `f`, leaving `f` at the first record;
/// returns it and its length in bytes.
fn read_header_from(p: &str, f: &mut std::fs::File) -> anyhow::Result<(BankHeader, usize)> {
    let mut head = Vec::new();
    Read::by_ref(f).take(24).read_to_end(&mut head).with_context(|| format!("reading bank {p}"))?;
    if head.len() == 24 && &head[..8] == MAGIC {
        // The header's JSON and its checksum follow the first 16 bytes.
        let jl = u64::from(u32::from_le_bytes([head[12], head[13], head[14], head[15]]));
        Read::by_ref(f).take(jl).read_to_end(&mut head).with_context(|| format!("reading bank {p}"))?;
    }
    parse_header(p, &head)
}

/// Verifies a bank file's header at the start of `bytes`; returns it and its length in bytes.
fn parse_header(p: &str, bytes: &[u8]) -> anyhow::Result<(BankHeader, usize)> {
    if bytes.len() < 24 || &bytes[..8] != MAGIC {
        bail!("{p}: not a unimpa memory bank (no '{}' header)", String::from_utf8_lossy(MAGIC));
    }
    let version = u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]);
    if version != VERSION {
        bail!("{p}: bank format version {version}, this build reads version {VERSION}");
    }
    let jl = u32::from_le_bytes([bytes[12], bytes[13], bytes[14], bytes[15]]) as usize;
    if bytes.len() < 16 + jl + 8 {
        bail!("{p}: truncated header ({} bytes, the header needs {})", bytes.len(), 16 + jl + 8);
    }
    let json = &bytes[16..16 + jl];
    let sum = u64::from_le_bytes(bytes[16 + jl..24 + jl].try_into().unwrap_or_default());
    if fnv1a(crate::FNV_OFFSET, json) != sum {
        bail!("{p}: header checksum mismatch (corrupt file)");
    }
    let header: BankHeader = serde_json::from_slice(json).map_err(|e| anyhow::anyhow!("{p}: bad header: {e}"))?;
    Ok((header, 24 + jl))
}

/// A verifying pass over a bank's records, fed block by block (so a 1 GB bank is never
/// in memory at once): each complete record's checksum is checked and each committed
/// group of entries handed on.
struct RecordScan<'a> {
    p: &'a str,
    l: BankLayout,
    side: Side,
    /// File length covered by the last commit.
    committed: u64,
    pending: Vec<Entry>,
    /// Records seen so far (the error messages' record number).
    index: usize,
}

impl<'a> RecordScan<'a> {
    fn new(p: &'a str, l: BankLayout, side: Side, base: u64) -> Self {
        Self { p, l, side, committed: base, pending: Vec::new(), index: 0 }
    }

    /// Verifies the complete records at the start of `bytes` (byte `base` of the file),
    /// handing each committed group to `on_commit`; returns the bytes they took. A record
    /// cut short at the end of `bytes` is left for the next block.
    fn feed(
        &mut self,
        bytes: &[u8],
        base: usize,
        on_commit: &mut impl FnMut(Vec<Entry>) -> anyhow::Result<()>,
    ) -> anyhow::Result<usize> {
        let (p, l, mut off) = (self.p, self.l, 0usize);
        while off < bytes.len() {
            let rest = &bytes[off..];
            let (at, index) = (base + off, self.index);
            if rest.len() < 9 {
                break;
            }
            if &rest[..4] != TAG {
                bail!("{p}: record {index} at byte {at}: bad tag (corrupt file)");
            }
            let len = u32::from_le_bytes([rest[4], rest[5], rest[6], rest[7]]) as usize;
            if len != l.payload_len() {
                bail!("{p}: record {index} at byte {at}: payload of {len} bytes, the layout needs {}", l.payload_len());
            }
            if rest.len() < RECORD_OVERHEAD + len {
                break;
            }
            let body = &rest[..9 + len];
            let sum = u64::from_le_bytes(rest[9 + len..17 + len].try_into().unwrap_or_default());
            if fnv1a(crate::FNV_OFFSET, body) != sum {
                bail!("{p}: record {index} at byte {at}: checksum mismatch (corrupt file)");
            }
            self.pending.push(Entry::decode(&rest[9..9 + len], &l, self.side));
            off += RECORD_OVERHEAD + len;
            self.index += 1;
            if rest[8] & COMMIT != 0 {
                on_commit(std::mem::take(&mut self.pending))?;
                self.committed = (base + off) as u64;
            }
        }
        Ok(off)
    }

    /// The file length covered by the last commit, and what lay beyond it (`torn`: the
    /// bytes of an incomplete last record).
    fn finish(self, torn: usize) -> (u64, Recovery) {
        (self.committed, Recovery { torn_bytes: torn, uncommitted: self.pending.len() })
    }
}

/// Verifies the records in `bytes`, which start at byte `base` of the file, handing each
/// committed group of entries to `on_commit`. Returns the file length covered by the last
/// commit (`base` if none) and what lay beyond it.
fn scan_records(
    p: &str,
    bytes: &[u8],
    base: usize,
    l: &BankLayout,
    side: Side,
    mut on_commit: impl FnMut(Vec<Entry>) -> anyhow::Result<()>,
) -> anyhow::Result<(u64, Recovery)> {
    let mut rs = RecordScan::new(p, *l, side, base as u64);
    let used = rs.feed(bytes, base, &mut on_commit)?;
    Ok(rs.finish(bytes.len() - used))
}

fn warn_recovery(p: &str, r: &Recovery, entries: usize) {
    if *r != Recovery::default() {
        tracing::warn!(
            bank = %p, torn_bytes = r.torn_bytes, uncommitted = r.uncommitted,
            entries, "bank ends with an interrupted append; it is ignored and overwritten by the next append"
        );
    }
}

/// Reads and verifies a bank file record by record, handing each committed
/// group of entries to `on_commit` (so a caller keeps what it needs of them).
fn scan(
    path: &Path,
    side: Side,
    mut on_commit: impl FnMut(&BankHeader, Vec<Entry>) -> anyhow::Result<()>,
) -> anyhow::Result<Scan> {
    let p = path.display().to_string();
    let mut f = std::fs::File::open(path).with_context(|| format!("reading bank {p}"))?;
    let (header, hl) = read_header_from(&p, &mut f)?;
    let l = header.layout;
    // Blocks of 8 MB (at least one record), the unread part of a record carried over.
    let block = (8usize << 20).max(l.payload_len() + RECORD_OVERHEAD) as u64;
    let mut buf = Vec::new();
    let (mut base, mut entries) = (hl, 0usize);
    let mut rs = RecordScan::new(&p, l, side, hl as u64);
    loop {
        let n = (&mut f).take(block).read_to_end(&mut buf).with_context(|| format!("reading bank {p}"))?;
        let used = rs.feed(&buf, base, &mut |group| {
            entries += group.len();
            on_commit(&header, group)
        })?;
        buf.drain(..used);
        base += used;
        if n == 0 {
            break;
        }
    }
    let (committed_len, recovery) = rs.finish(buf.len());
    warn_recovery(&p, &recovery, entries);
    Ok(Scan { header, committed_len, recovery })
}

/// Checks `entries` against the layout and the episodes already in the file
/// (`last`: the episode of the file's last entry, which they may continue;
/// `seen`: every episode in it), writes them after `committed_len` in one go,
/// fsync'ed, their last record carrying the commit flag, and returns the bytes
/// written. Leftovers of an interrupted append are truncated away first.
fn write_records(
    path: &Path,
    l: &BankLayout,
    committed_len: u64,
    last: Option<u64>,
    seen: &[u64],
    entries: &[Entry],
) -> anyhow::Result<u64> {
    let mut seen = seen.to_vec();
    for (i, e) in entries.iter().enumerate() {
        e.check(l)?;
        let continues = if i == 0 { last == Some(e.episode) } else { entries[i - 1].episode == e.episode };
        if !continues && seen.contains(&e.episode) {
            bail!(
                "{}: episode {} already has entries that are not the last ones; episodes must be contiguous",
                path.display(),
                e.episode
            );
        }
        seen.push(e.episode);
    }
    let mut buf = Vec::with_capacity(entries.len() * (l.payload_len() + RECORD_OVERHEAD));
    for (i, e) in entries.iter().enumerate() {
        e.encode(if i + 1 == entries.len() { COMMIT } else { 0 }, &mut buf);
    }
    let mut f = std::fs::OpenOptions::new()
        .write(true)
        .open(path)
        .with_context(|| format!("opening bank {} for append", path.display()))?;
    // Drop an interrupted append's leftovers before writing.
    f.set_len(committed_len)?;
    f.seek(SeekFrom::Start(committed_len))?;
    f.write_all(&buf).with_context(|| format!("appending to bank {}", path.display()))?;
    f.sync_data()?;
    Ok(buf.len() as u64)
}

/// Where entries can be appended: a loaded [`Bank`], or a [`BankAppender`].
pub trait AppendEntries {
    fn append(&mut self, entries: Vec<Entry>) -> anyhow::Result<()>;
}

impl AppendEntries for Bank {
    fn append(&mut self, entries: Vec<Entry>) -> anyhow::Result<()> {
        Bank::append(self, entries)
    }
}

/// A bank file opened only to append to it (online memory growth): the file is
/// verified as [`Bank::open`] verifies it, but only the episode ids and the
/// entry count are kept, not the entries and their key and value indices (a
/// loaded bank holds about twice its file in memory). Appends write the same
/// bytes as [`Bank::append`].
pub struct BankAppender {
    pub path: PathBuf,
    pub header: BankHeader,
    pub recovery: Recovery,
    committed_len: u64,
    episodes: Vec<u64>,
    len: usize,
}

impl BankAppender {
    pub fn open(path: &Path) -> anyhow::Result<Self> {
        let (mut episodes, mut len) = (Vec::new(), 0usize);
        let scan = scan(path, Side::Action, |_, entries| {
            for e in &entries {
                if episodes.last() != Some(&e.episode) {
                    episodes.push(e.episode);
                }
            }
            len += entries.len();
            Ok(())
        })?;
        Ok(Self {
            path: path.to_path_buf(),
            header: scan.header,
            recovery: scan.recovery,
            committed_len: scan.committed_len,
            episodes,
            len,
        })
    }

    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Episode ids in bank order.
    pub fn episode_ids(&self) -> Vec<u64> {
        self.episodes.clone()
    }

    pub fn append(&mut self, entries: Vec<Entry>) -> anyhow::Result<()> {
        if entries.is_empty() {
            return Ok(());
        }
        let n = write_records(
            &self.path,
            &self.header.layout,
            self.committed_len,
            self.episodes.last().copied(),
            &self.episodes,
            &entries,
        )?;
        self.committed_len += n;
        self.recovery = Recovery::default();
        for e in &entries {
            if self.episodes.last() != Some(&e.episode) {
                self.episodes.push(e.episode);
            }
        }
        self.len += entries.len();
        Ok(())
    }
}

impl AppendEntries for BankAppender {
    fn append(&mut self, entries: Vec<Entry>) -> anyhow::Result<()> {
        BankAppender::append(self, entries)
    }
}

impl Bank {
    /// Creates an empty bank file (refuses to overwrite one).
    pub fn create(path: &Path, layout: BankLayout, encoders: &str, views: &[String]) -> anyhow::Result<Self> {
        if views.len() != layout.views {
            bail!("bank {}: {} view names for a layout of {} views", path.display(), views.len(), layout.views);
        }
        let header = BankHeader {
            format: "unimpa-memory-bank".into(),
            version: VERSION,
            layout,
            encoders: encoders.into(),
            views: views.to_vec(),
        };
        let bytes = header_bytes(&header)?;
        let mut f = std::fs::OpenOptions::new()
            .write(true)
            .create_new(true)
            .open(path)
            .with_context(|| format!("creating bank {}", path.display()))?;
        f.write_all(&bytes)?;
        f.sync_all()?;
        Ok(Self::empty(path, header, bytes.len() as u64, Side::Full))
    }

    fn empty(path: &Path, header: BankHeader, committed_len: u64, side: Side) -> Self {
        let l = header.layout;
        let views = if side == Side::Full { l.views } else { 0 };
        Self {
            path: path.to_path_buf(),
            entries: Vec::new(),
            recovery: Recovery::default(),
            visual: (0..views).map(|_| KeyIndex::new(l.d_m)).collect(),
            action: KeyIndex::new(l.d_m),
            values_a: Rows::new(l.value_a_len()),
            values_v: (0..views).map(|_| Rows::new(l.value_v_len())).collect(),
            side,
            header,
            committed_len,
        }
    }

    /// Loads a bank: every acknowledged entry, verified record by record.
    pub fn open(path: &Path) -> anyhow::Result<Self> {
        Self::open_side(path, Side::Full)
    }

    /// Loads the action side of a bank (what the action prior retrieves from): every
    /// record is verified as by [`Bank::open`], but the entries keep no visual keys or
    /// values and there is no visual index, and the action key and value are held once
    /// (in the index and the value store; the entry keeps the chunk). Online memory growth
    /// appends full entries to the full bank file; a prior holding it this way costs the
    /// action side of each entry once (8% of the file at the small preset), not twice the
    /// file. [`Bank::reload_if_grown`] keeps the same side; [`Bank::append`] and
    /// [`Bank::export_action_side`] are refused.
    pub fn open_action_side(path: &Path) -> anyhow::Result<Self> {
        Self::open_side(path, Side::Action)
    }

    fn open_side(path: &Path, side: Side) -> anyhow::Result<Self> {
        let mut bank: Option<Bank> = None;
        let scan = scan(path, side, |h, entries| {
            let b = bank.get_or_insert_with(|| Self::empty(path, h.clone(), 0, side));
            for e in entries {
                b.index(e)?;
            }
            Ok(())
        })?;
        let mut bank = bank.unwrap_or_else(|| Self::empty(path, scan.header.clone(), 0, side));
        bank.committed_len = scan.committed_len;
        bank.recovery = scan.recovery;
        Ok(bank)
    }

    /// What this bank keeps of each entry.
    pub fn side(&self) -> Side {
        self.side
    }

    /// Bytes of entry data this bank holds in memory (every vector's capacity): what a
    /// loaded bank costs, for the soak's accounting and the tests.
    pub fn held_bytes(&self) -> usize {
        let f = std::mem::size_of::<f32>();
        let entries: usize = self
            .entries
            .iter()
            .map(|e| {
                std::mem::size_of::<Entry>()
                    + f * (e.keys_v.capacity()
                        + e.values_v.capacity()
                        + e.key_a.capacity()
                        + e.value_a.capacity()
                        + e.chunk.capacity())
            })
            .sum::<usize>()
            + std::mem::size_of::<Entry>() * (self.entries.capacity() - self.entries.len());
        let values = self.values_a.held_bytes() + self.values_v.iter().map(Rows::held_bytes).sum::<usize>();
        let keys = self.action.held_bytes() + self.visual.iter().map(KeyIndex::held_bytes).sum::<usize>();
        entries + values + keys
    }

    fn index(&mut self, mut e: Entry) -> anyhow::Result<()> {
        let l = self.header.layout;
        for v in 0..self.visual.len() {
            self.visual[v]
                .push_entries(e.episode, &e.keys_v[v * l.d_m..(v + 1) * l.d_m])
                .map_err(|m| anyhow::anyhow!("{}: {m}", self.path.display()))?;
            self.values_v[v].push(&e.values_v[v * l.value_v_len()..(v + 1) * l.value_v_len()]);
        }
        // u_v, most of an entry's bytes, is held once: in the value store the pooling reads.
        e.values_v = Vec::new();
        self.action.push_entries(e.episode, &e.key_a).map_err(|m| anyhow::anyhow!("{}: {m}", self.path.display()))?;
        self.values_a.push(&e.value_a);
        if self.side == Side::Action {
            // The index holds the action key (normalised) and the value store u_a: the
            // action prior reads those and the entry's chunk, so the entry keeps only that.
            e.key_a = Vec::new();
            e.value_a = Vec::new();
        }
        self.entries.push(e);
        Ok(())
    }

    /// Appends entries durably: when this returns Ok they survive a kill -9
    /// (written in one go, fsync'ed, committed by their last record). Entries
    /// of one episode must be contiguous; an episode may be continued by the
    /// next append (within-rollout insertion).
    pub fn append(&mut self, entries: Vec<Entry>) -> anyhow::Result<()> {
        if entries.is_empty() {
            return Ok(());
        }
        if self.side != Side::Full {
            bail!(
                "bank {}: loaded with its action side only (Bank::open_action_side); append through Bank::open or BankAppender",
                self.path.display()
            );
        }
        let last = self.entries.last().map(|e| e.episode);
        let n = write_records(&self.path, &self.header.layout, self.committed_len, last, &self.episode_ids(), &entries)?;
        self.committed_len += n;
        self.recovery = Recovery::default();
        for e in entries {
            self.index(e)?;
        }
        Ok(())
    }

    pub fn len(&self) -> usize {
        self.entries.len()
    }

    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }

    /// Episode ids in bank order.
    /// The deployment bank: the same entries without the visual side (keys
    /// and values of every view), which only training reads (the pixel
    /// head's memory). The action prior (biased flow, nn-copy) works on it
    /// unchanged; online growth needs the full bank.
    pub fn export_action_side(&self, path: &Path) -> anyhow::Result<Bank> {
        if self.side != Side::Full {
            bail!(
                "bank {}: loaded with its action side only (Bank::open_action_side); export from Bank::open",
                self.path.display()
            );
        }
        let layout = BankLayout { views: 0, ..self.header.layout };
        let mut out = Bank::create(path, layout, &self.header.encoders, &[])?;
        for ep in self.entries.chunk_by(|a, b| a.episode == b.episode) {
            out.append(ep.iter().map(|e| Entry { keys_v: Vec::new(), values_v: Vec::new(), ..e.clone() }).collect())?;
        }
        Ok(out)
    }

    /// Reads what another process (the deployment's memory writer) appended to the
    /// file since it was loaded; true when it added entries. Only the bytes after the
    /// last commit this bank has seen are read and verified (after checking that the
    /// header is the same), so a 1 GB bank grown by one episode costs that episode's
    /// records, not a reload of the file. A torn tail of an append in progress is left
    /// out, as on any load; a corrupt record leaves the bank as it was and is the error.
    pub fn reload_if_grown(&mut self) -> anyhow::Result<bool> {
        let p = self.path.display().to_string();
        let mut f = std::fs::File::open(&self.path).with_context(|| format!("bank {p}"))?;
        let len = f.metadata().with_context(|| format!("bank {p}"))?.len();
        if len <= self.committed_len {
            return Ok(false);
        }
        let changed = || anyhow::anyhow!("bank {p}: its header changed while it was open (another bank written over it?)");
        let mut head = vec![0u8; 16];
        f.read_exact(&mut head).with_context(|| format!("reading bank {p}"))?;
        let jl = u64::from(u32::from_le_bytes([head[12], head[13], head[14], head[15]]));
        if 24 + jl > self.committed_len {
            return Err(changed());
        }
        head.resize(24 + jl as usize, 0);
        f.read_exact(&mut head[16..]).with_context(|| format!("reading bank {p}"))?;
        if parse_header(&p, &head).map_err(|_| changed())?.0 != self.header {
            return Err(changed());
        }
        let mut tail = Vec::with_capacity((len - self.committed_len) as usize);
        f.seek(SeekFrom::Start(self.committed_len))
            .and_then(|_| f.read_to_end(&mut tail))
            .with_context(|| format!("reading bank {p}"))?;
        let mut groups = Vec::new();
        let (committed, recovery) = scan_records(&p, &tail, self.committed_len as usize, &self.header.layout, self.side, |g| {
            groups.push(g);
            Ok(())
        })?;
        let before = self.entries.len();
        for e in groups.into_iter().flatten() {
            self.index(e)?;
        }
        warn_recovery(&p, &recovery, self.entries.len());
        self.committed_len = committed;
        self.recovery = recovery;
        Ok(self.entries.len() > before)
    }

    pub fn episode_ids(&self) -> Vec<u64> {
        self.action.episodes().iter().map(|e| e.0).collect()
    }

    pub fn keys(&self, dir: Direction) -> &KeyIndex {
        match dir {
            Direction::Visual(v) => &self.visual[v],
            Direction::Action => &self.action,
        }
    }

    /// Retrieval weights `(entry, weight)` of query `q` in direction `dir`.
    pub fn retrieve(&self, dir: Direction, q: &[f32], mode: Mode) -> anyhow::Result<Vec<(usize, f32)>> {
        if let Direction::Visual(v) = dir {
            if v >= self.visual.len() {
                bail!("bank has {} views, asked for view {v}", self.visual.len());
            }
        }
        self.keys(dir).retrieve(q, mode).map_err(|m| anyhow::anyhow!("{}: {m}", self.path.display()))
    }

    /// [`Bank::retrieve`] leaving out every entry of episode `exclude`.
    pub fn retrieve_excluding(&self, dir: Direction, q: &[f32], mode: Mode, exclude: u64) -> anyhow::Result<Vec<(usize, f32)>> {
        self.keys(dir).retrieve_excluding(q, mode, exclude).map_err(|m| anyhow::anyhow!("{}: {m}", self.path.display()))
    }

    /// `sum_j w_j u_j` over the values of direction `dir`.
    pub fn pool(&self, dir: Direction, weights: &[(usize, f32)]) -> Vec<f32> {
        match dir {
            Direction::Visual(v) => self.values_v[v].pool(weights),
            Direction::Action => self.values_a.pool(weights),
        }
    }

    /// Entry `i`'s visual values `[V, T_v, d_m]`, every view's (a copy out of the value
    /// stores, where a loaded bank holds them; empty on an action-side bank).
    pub fn entry_values_v(&self, i: usize) -> Vec<f32> {
        self.values_v.iter().flat_map(|s| s.row(i).iter().copied()).collect()
    }

    /// Entry `i` whole, its visual values copied back from the value stores: what was
    /// appended, e.g. to append it to another bank (a full bank's `entries[i]` has an
    /// empty `values_v`, and the bank file refuses an entry without them).
    pub fn entry(&self, i: usize) -> Entry {
        let mut e = self.entries[i].clone();
        if self.side == Side::Full {
            e.values_v = self.entry_values_v(i);
        }
        e
    }

    /// Entry `i`'s value in direction `dir` (`u_v` of view `v` or `u_a`); on an
    /// action-side bank this is where `u_a` is (its entries keep only the chunk).
    pub fn value(&self, dir: Direction, i: usize) -> &[f32] {
        match dir {
            Direction::Visual(v) => self.values_v[v].row(i),
            Direction::Action => self.values_a.row(i),
        }
    }
}
