//! The background pipeline: a fetch thread maps (local) or downloads through the cache (remote)
//! the shards of the next steps, a decode thread gathers and converts each step's batch, and
//! bounded channels between them and the consumer give back-pressure. Residency is the union of
//! the steps in flight; from a remote store a shard no step in flight needs is released (and may
//! be evicted from the cache); from a local store it stays mapped in the dataset, as random
//! access keeps it ([`LoaderOptions::keep_mapped`]). An epoch whose shards are all mapped
//! already (a local store after its first epoch) needs nothing fetched: its steps are made on
//! the decode thread itself, which saves a thread hand-off and a wake-up per step (about 5 %
//! of a 2-core machine's throughput). Either way the same steps yield the same batches.

use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::{sync_channel, Receiver, SyncSender};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;

use rayon::ThreadPool;

use super::views::views_of;
use super::{Cursor, EpochOrder, EpochPlan, Layout, StreamOptions, StreamState, Topology};
use crate::error::{Error, Result};
use crate::format::shard::ShardColumns;
use crate::format::PATCH_BYTES;
use crate::load::gather::{gather_f32_from, gather_from};
use crate::load::{Dataset, Normalize};

/// How each batch is delivered.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Decode {
    /// The stored bytes, 4096 per patch.
    U8,
    /// `size`×`size` f32 per patch (64, or 32 = exact 2×2 mean), as [`Dataset::gather_f32`].
    F32 {
        /// 32 or 64.
        size: usize,
        /// Normalization.
        normalize: Normalize,
    },
}

/// A batch's pixels.
#[derive(Clone, Debug, PartialEq)]
pub enum BatchData {
    /// `Decode::U8`.
    U8(Vec<u8>),
    /// `Decode::F32`.
    F32(Vec<f32>),
}

/// One step's batch for this rank.
#[derive(Clone, Debug, PartialEq)]
pub struct StreamBatch {
    /// Epoch.
    pub epoch: u64,
    /// Step within the epoch's plan (counted from the plan's start).
    pub step: u64,
    /// Patch stream: the label of each patch. Point stream: the B labels (distinct).
    pub labels: Vec<u32>,
    /// Dataset indices, in order. Point stream: patch-major, `indices[j·B + i]` is the j-th
    /// view of `labels[i]` (so with k = 2, anchors = `indices[..B]`, positives = `indices[B..]`).
    pub indices: Vec<u32>,
    /// Their pixels, in the same order.
    pub data: BatchData,
}

/// Pipeline settings (none of them changes what is yielded).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[non_exhaustive]
pub struct LoaderOptions {
    /// Steps fetched ahead of the one being decoded (≥ 1, default 2).
    pub prefetch: usize,
    /// The delivered format (default f32 32×32 per-patch normalized).
    pub decode: Decode,
    /// Keep every shard mapped in the dataset once read (as random access does), so later
    /// epochs find their page tables filled. Default: on for local stores, off for remote
    /// ones (a mapping pins its cache entry, and the cache limit needs shards released).
    pub keep_mapped: Option<bool>,
}

impl Default for LoaderOptions {
    fn default() -> Self {
        LoaderOptions {
            prefetch: 2,
            decode: Decode::F32 {
                size: 32,
                normalize: Normalize::PerPatch,
            },
            keep_mapped: None,
        }
    }
}

impl LoaderOptions {
    /// Steps whose shards may be held at once: the prefetched ones, the one being fetched, the
    /// one being decoded and the one waiting for the consumer.
    pub fn steps_in_flight(&self) -> u64 {
        self.prefetch as u64 + 3
    }
}

/// What the pipeline has done (for the stated memory and cache bounds).
#[derive(Debug, Default)]
pub struct LoaderStats {
    resident: AtomicU64,
    peak_resident: AtomicU64,
    loads: AtomicU64,
    inline_steps: AtomicU64,
}

impl LoaderStats {
    /// Shards held now.
    pub fn resident(&self) -> u64 {
        self.resident.load(Ordering::Relaxed)
    }

    /// Most shards held at once.
    pub fn peak_resident(&self) -> u64 {
        self.peak_resident.load(Ordering::Relaxed)
    }

    /// Shard loads (a shard read again after it was released counts again).
    pub fn loads(&self) -> u64 {
        self.loads.load(Ordering::Relaxed)
    }

    /// Steps made on the decode thread itself: an epoch whose shards a local store keeps
    /// mapped already needs no fetch thread ([`LoaderOptions::keep_mapped`]).
    pub fn inline_steps(&self) -> u64 {
        self.inline_steps.load(Ordering::Relaxed)
    }
}

/// A loaded shard, counted in [`LoaderStats::resident`] while any step holds it.
struct Resident {
    columns: ShardColumns,
    first: u32,
    /// Patch streams: the label of each of the shard's patches (4 bytes per 4096 of pixels).
    labels: Vec<u32>,
    stats: Arc<LoaderStats>,
}

impl Drop for Resident {
    fn drop(&mut self) {
        self.stats.resident.fetch_sub(1, Ordering::Relaxed);
    }
}

/// A step whose shards are loaded.
struct Job {
    step: u64,
    /// Point stream: the step's labels. Patch stream: `None`, looked up beside the decode.
    labels: Option<Vec<u32>>,
    indices: Vec<u32>,
    shards: Vec<(usize, Arc<Resident>)>,
}

/// One rank's stream: yields this rank's batches of the current epoch in step order.
pub struct StreamLoader {
    dataset: Arc<Dataset>,
    layout: Arc<Layout>,
    options: StreamOptions,
    topology: Topology,
    rank: u32,
    loader: LoaderOptions,
    plan: EpochPlan,
    /// `Some(w)`: this loader is worker w of the rank and yields only its steps.
    worker: Option<u32>,
    /// One past the last step of `plan` the consumer has taken (with a worker, the steps
    /// before it are the other workers', taken by the same consumer in step order).
    taken: u64,
    stats: Arc<LoaderStats>,
    pool: BufferPool,
    /// Where the pipeline's parallel work runs (`None`: rayon's global pool).
    threads: Option<Arc<ThreadPool>>,
    pipeline: Option<Pipeline>,
}

/// Pixel buffers handed back with [`StreamLoader::recycle`], reused by the decoder (a fresh
/// buffer costs a page-faulting, zeroing allocation as large as the batch).
type BufferPool = Arc<Mutex<Vec<BatchData>>>;

/// Takes pixel buffers back for a loader's decoder to reuse ([`StreamLoader::recycler`]).
#[derive(Clone)]
pub struct Recycler(BufferPool);

impl std::fmt::Debug for Recycler {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("Recycler")
    }
}

impl Recycler {
    /// Keeps `data` for a later batch (or drops it when enough buffers wait already).
    pub fn give(&self, data: BatchData) {
        if let Ok(mut pool) = self.0.lock() {
            if pool.len() < POOL_BUFFERS {
                pool.push(data);
            }
        }
    }
}

/// Buffers kept for reuse: the batches in flight.
const POOL_BUFFERS: usize = 4;

impl std::fmt::Debug for StreamLoader {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("StreamLoader")
            .field("epoch", &self.epoch())
            .field("rank", &self.rank)
            .field("taken", &self.taken)
            .field("steps", &self.plan.steps())
            .finish()
    }
}

impl StreamLoader {
    /// Rank `rank`'s stream of `ds` from the start of epoch 0.
    pub fn new(
        ds: Arc<Dataset>,
        options: StreamOptions,
        topology: Topology,
        rank: u32,
        loader: LoaderOptions,
    ) -> Result<Self> {
        let state = StreamState::start(ds.id(), options, 0);
        Self::resume(ds, &state, topology, rank, loader)
    }

    /// Continues from `state` (refused when it belongs to another version or options); the
    /// topology may differ from the one that saved it.
    pub fn resume(
        ds: Arc<Dataset>,
        state: &StreamState,
        topology: Topology,
        rank: u32,
        loader: LoaderOptions,
    ) -> Result<Self> {
        // The options are checked where the order is built (plan_for → EpochOrder::new).
        state.check_version(&ds.id())?;
        if rank >= topology.world_size {
            return Err(Error::input(
                "stream rank",
                rank,
                format!("must be < world_size = {}", topology.world_size),
            ));
        }
        if loader.prefetch == 0 {
            return Err(Error::input("stream prefetch", 0, "must be ≥ 1"));
        }
        if let Decode::F32 { size, .. } = loader.decode {
            if size != 32 && size != 64 {
                return Err(Error::input("stream decode size", size, "must be 64 or 32"));
            }
        }
        let layout = Arc::new(Layout::for_options(&ds, &state.options)?);
        let plan = plan_for(
            &layout,
            &state.options,
            topology,
            state.epoch,
            state.samples_seen,
        )?;
        let me = StreamLoader {
            dataset: ds,
            layout,
            options: state.options.clone(),
            topology,
            rank,
            loader,
            plan,
            worker: None,
            taken: 0,
            stats: Arc::new(LoaderStats::default()),
            pool: BufferPool::default(),
            threads: None,
            pipeline: None,
        };
        me.check_cache()?;
        Ok(me)
    }

    /// Makes this loader worker `worker` of its rank's `topology.workers` loader workers: it
    /// yields only the steps t ≡ `worker` (mod K) (SPEC.md §9.3), and K loaders, one per
    /// worker, yield between them the rank's stream, which a consumer taking their batches in
    /// turn (as a PyTorch `DataLoader` does) receives in step order. Its
    /// [`state`](Self::state) then assumes the steps before its last one were taken from the
    /// other workers: the state of that consumer. Without this call a loader yields every step.
    pub fn for_worker(mut self, worker: u32) -> Result<Self> {
        let workers = self.topology.workers;
        if worker >= workers {
            return Err(Error::input(
                "stream worker",
                worker,
                format!("must be < workers = {workers}"),
            ));
        }
        self.pipeline = None;
        self.worker = Some(worker);
        Ok(self)
    }

    /// Runs the pipeline's parallel work (the gathers) on `pool` instead of rayon's global
    /// pool: a process that may `fork` (Python, a PyTorch DataLoader) needs a pool of its own
    /// in each process ([`crate::process::per_process`]), as the global pool's threads stay in
    /// the parent.
    pub fn on_pool(mut self, pool: Arc<ThreadPool>) -> Self {
        self.pipeline = None;
        self.threads = Some(pool);
        self
    }

    /// Steps between two of this loader's: K for a worker, else 1.
    fn stride(&self) -> u64 {
        match self.worker {
            Some(_) => u64::from(self.topology.workers),
            None => 1,
        }
    }

    /// The next step this loader yields: the first of its steps at or after `taken`.
    fn next_step(&self) -> u64 {
        match self.worker {
            Some(w) => {
                let k = u64::from(self.topology.workers);
                let behind = (u64::from(w) + k - self.taken % k) % k;
                self.taken.saturating_add(behind)
            }
            None => self.taken,
        }
    }

    /// Refuses a cache whose limit cannot hold the shards the pipeline may hold at once.
    fn check_cache(&self) -> Result<()> {
        let Some(cache) = self.dataset.store().cache() else {
            return Ok(());
        };
        let Some(limit) = cache.limit() else {
            return Ok(());
        };
        let shards = self.resident_bound();
        let largest = self.largest_shard();
        let need = shards.saturating_mul(largest);
        if need > limit {
            return Err(Error::input(
                format!("cache limit of {}", cache.dir().display()),
                limit,
                format!(
                    "this stream may hold {shards} shards of up to {largest} bytes at once ({need} bytes): raise the limit, or lower block_shards or prefetch"
                ),
            ));
        }
        Ok(())
    }

    fn largest_shard(&self) -> u64 {
        let shards = &self.dataset.manifest().shards;
        self.layout
            .shards
            .iter()
            .map(|(s, _)| shards[*s as usize].raw_size)
            .max()
            .unwrap_or(0)
    }

    /// The bound on shards this loader holds at once ([`EpochPlan::resident_shards`] for the
    /// steps in flight).
    pub fn resident_bound(&self) -> u64 {
        self.plan.resident_shards(self.loader.steps_in_flight())
    }

    /// Hands a consumed batch's pixel buffer back for reuse (optional; saves an allocation
    /// and a page-faulting zero fill per batch).
    pub fn recycle(&self, batch: StreamBatch) {
        self.recycler().give(batch.data);
    }

    /// A handle that takes pixel buffers back for reuse from anywhere (e.g. when the array
    /// that a consumer wrapped a batch's buffer in is freed).
    pub fn recycler(&self) -> Recycler {
        Recycler(Arc::clone(&self.pool))
    }

    /// The pipeline's counters.
    pub fn stats(&self) -> &LoaderStats {
        &self.stats
    }

    /// The epoch being streamed.
    pub fn epoch(&self) -> u64 {
        self.plan.order().epoch()
    }

    /// The current epoch's plan.
    pub fn plan(&self) -> &EpochPlan {
        &self.plan
    }

    /// Where the training loop is: the steps it has taken, over all ranks. At the end of an
    /// epoch this is the start of the next one.
    pub fn state(&self) -> StreamState {
        let (epoch, seen) = if self.taken >= self.plan.steps() {
            // Saturating: the epoch may come from a hostile state.
            (self.epoch().saturating_add(1), 0)
        } else {
            let seen = self.plan.start() + self.taken * self.topology.global_batch();
            (self.epoch(), seen)
        };
        StreamState {
            samples_seen: seen,
            ..StreamState::start(self.dataset.id(), self.options.clone(), epoch)
        }
    }

    /// Moves to the start of `epoch` (stopping the current pipeline).
    pub fn set_epoch(&mut self, epoch: u64) -> Result<()> {
        self.pipeline = None;
        self.plan = plan_for(&self.layout, &self.options, self.topology, epoch, 0)?;
        self.taken = 0;
        Ok(())
    }

    fn start_pipeline(&mut self) -> &mut Pipeline {
        let keep_mapped = self
            .loader
            .keep_mapped
            .unwrap_or(!self.dataset.store().is_remote());
        let inline = keep_mapped
            && self
                .layout
                .shards
                .iter()
                .all(|(s, _)| self.dataset.is_mapped(*s as usize));
        let setup = Setup {
            dataset: Arc::clone(&self.dataset),
            plan: self.plan.clone(),
            rank: self.rank,
            first_step: self.next_step(),
            stride: self.stride(),
            decode: self.loader.decode,
            keep_mapped,
            inline,
            stats: Arc::clone(&self.stats),
            pool: Arc::clone(&self.pool),
            threads: self.threads.clone(),
        };
        self.pipeline
            .get_or_insert_with(|| Pipeline::start(setup, self.loader.prefetch))
    }
}

impl Iterator for StreamLoader {
    type Item = Result<StreamBatch>;

    /// The next batch of this epoch (`None` at its end: call [`StreamLoader::set_epoch`]). An
    /// error (a shard that fails its checks, a download that failed after retries) names the
    /// shard and ends the epoch's pipeline.
    fn next(&mut self) -> Option<Result<StreamBatch>> {
        if self.next_step() >= self.plan.steps() {
            // A worker whose last step came before the epoch's last: the epoch is done.
            self.taken = self.plan.steps();
            self.pipeline = None;
            return None;
        }
        let received = self.start_pipeline().batches.recv();
        match received {
            Ok(Ok(batch)) => {
                self.taken = batch.step + 1;
                Some(Ok(batch))
            }
            Ok(Err(e)) => {
                self.pipeline = None;
                Some(Err(e))
            }
            Err(_) => {
                self.pipeline = None;
                Some(Err(Error::input(
                    "stream pipeline",
                    "stopped",
                    "a loader thread ended without a result",
                )))
            }
        }
    }
}

fn plan_for(
    layout: &Layout,
    options: &StreamOptions,
    topology: Topology,
    epoch: u64,
    start: u64,
) -> Result<EpochPlan> {
    let order = Arc::new(EpochOrder::new(layout, options, epoch)?);
    EpochPlan::new(order, topology, start)
}

/// Everything the threads of one epoch need.
struct Setup {
    dataset: Arc<Dataset>,
    plan: EpochPlan,
    rank: u32,
    first_step: u64,
    /// Steps from one job to the next (a worker's K).
    stride: u64,
    decode: Decode,
    keep_mapped: bool,
    /// Every shard of the epoch is mapped already: making a job maps nothing and never
    /// blocks, so the decode thread makes its own (no fetch thread, no hand-off per step).
    inline: bool,
    stats: Arc<LoaderStats>,
    pool: BufferPool,
    threads: Option<Arc<ThreadPool>>,
}

impl Setup {
    /// Runs `f` (a step's loads or its decode) on the loader's pool when it has one: the
    /// pipeline thread waits while the pool's threads work. (The loops themselves stay off
    /// the pool: a loop blocked on a channel would hold a pool thread.)
    fn on_pool<T: Send>(&self, f: impl FnOnce() -> T + Send) -> T {
        match &self.threads {
            Some(pool) => pool.install(f),
            None => f(),
        }
    }

    /// A point stream (`views > 0`): its units are labels, each step's batch their views.
    fn is_point_stream(&self) -> bool {
        self.plan.order().options().views > 0
    }

    /// A recycled buffer of the wanted kind, or a new one; `len` values long.
    fn buffer_u8(&self, len: usize) -> Vec<u8> {
        let mut v = match self.take(|d| matches!(d, BatchData::U8(_))) {
            Some(BatchData::U8(v)) => v,
            _ => Vec::new(),
        };
        v.resize(len, 0);
        v
    }

    fn buffer_f32(&self, len: usize) -> Vec<f32> {
        let mut v = match self.take(|d| matches!(d, BatchData::F32(_))) {
            Some(BatchData::F32(v)) => v,
            _ => Vec::new(),
        };
        v.resize(len, 0.0);
        v
    }

    /// The most recently recycled buffer of the kind: the one likeliest still in cache.
    fn take(&self, kind: impl Fn(&BatchData) -> bool) -> Option<BatchData> {
        let mut pool = self.pool.lock().ok()?;
        let at = pool.iter().rposition(kind)?;
        Some(pool.swap_remove(at))
    }
}

/// The two threads of one epoch; dropping it stops and joins them.
struct Pipeline {
    batches: Receiver<Result<StreamBatch>>,
    stop: Arc<AtomicBool>,
    threads: Vec<JoinHandle<()>>,
}

impl Pipeline {
    fn start(setup: Setup, prefetch: usize) -> Self {
        let (job_tx, job_rx) = sync_channel::<Result<Job>>(prefetch);
        // One decoded batch waits for the consumer, so the decoder goes on to the next step
        // without waiting for the consumer's thread to wake (a batch holds pixels, no shard).
        let (batch_tx, batch_rx) = sync_channel::<Result<StreamBatch>>(1);
        let stop = Arc::new(AtomicBool::new(false));
        let setup = Arc::new(setup);
        if setup.inline {
            let thread = std::thread::Builder::new()
                .name("porepatch-stream".into())
                .spawn({
                    let (setup, stop) = (Arc::clone(&setup), Arc::clone(&stop));
                    move || inline_loop(&setup, &stop, &batch_tx)
                });
            // A failed spawn drops the sender: the receiver reports a stopped pipeline.
            return Pipeline {
                batches: batch_rx,
                stop,
                threads: thread.into_iter().collect(),
            };
        }
        let fetch = {
            let (setup, stop) = (Arc::clone(&setup), Arc::clone(&stop));
            std::thread::Builder::new()
                .name("porepatch-fetch".into())
                .spawn(move || fetch_loop(&setup, &stop, &job_tx))
        };
        let decode = {
            let setup = Arc::clone(&setup);
            std::thread::Builder::new()
                .name("porepatch-decode".into())
                .spawn(move || decode_loop(&setup, &job_rx, &batch_tx))
        };
        let mut threads = Vec::new();
        for t in [fetch, decode] {
            match t {
                Ok(handle) => threads.push(handle),
                // The receiver then reports a stopped pipeline.
                Err(_) => stop.store(true, Ordering::Relaxed),
            }
        }
        Pipeline {
            batches: batch_rx,
            stop,
            threads,
        }
    }
}

impl Drop for Pipeline {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        // Closing the receiver unblocks the decoder, whose exit unblocks the fetcher.
        let (_, closed) = sync_channel(0);
        drop(std::mem::replace(&mut self.batches, closed));
        for t in self.threads.drain(..) {
            let _ = t.join();
        }
    }
}

/// Each step's job (its indices, its shards loaded and kept while a later step needs them)
/// handed to `emit` in step order, until `emit` says stop (false) or a step fails.
fn step_loop(setup: &Setup, stop: &AtomicBool, mut emit: impl FnMut(Result<Job>) -> bool) {
    let mut cursor: Cursor = setup.plan.order().cursor();
    let mut resident: HashMap<usize, Arc<Resident>> = HashMap::new();
    // Invariant: the stride is K ≥ 1 (Topology::check) or 1.
    let stride = usize::try_from(setup.stride).unwrap_or(usize::MAX);
    for step in (setup.first_step..setup.plan.steps()).step_by(stride) {
        if stop.load(Ordering::Relaxed) {
            return;
        }
        let job = setup.on_pool(|| load_step(setup, &mut cursor, &mut resident, step));
        let failed = job.is_err();
        if !emit(job) || failed {
            return;
        }
    }
}

/// Fetch thread: the jobs, ahead of the decoder.
fn fetch_loop(setup: &Setup, stop: &AtomicBool, out: &SyncSender<Result<Job>>) {
    step_loop(setup, stop, |job| out.send(job).is_ok());
}

/// The one thread of an inline pipeline: each job decoded as soon as it is made. (Making the
/// next job beside the decode, with `rayon::join`, measured no faster: a job takes ~20 µs.)
fn inline_loop(setup: &Setup, stop: &AtomicBool, out: &SyncSender<Result<StreamBatch>>) {
    step_loop(setup, stop, |job| {
        setup.stats.inline_steps.fetch_add(1, Ordering::Relaxed);
        let batch = job.and_then(|job| setup.on_pool(|| decode(setup, job)));
        let failed = batch.is_err();
        out.send(batch).is_ok() && !failed
    });
}

fn load_step(
    setup: &Setup,
    cursor: &mut Cursor,
    resident: &mut HashMap<usize, Arc<Resident>>,
    step: u64,
) -> Result<Job> {
    let ds = &setup.dataset;
    let positions = setup.plan.positions(setup.rank, step);
    // A step is one batch: at most u32::MAX positions.
    let mut units = Vec::with_capacity((positions.end - positions.start) as usize);
    cursor.extend_indices(positions, &mut units);
    let points = setup.is_point_stream();
    let first_patch = |u: u32| -> Result<usize> {
        Ok(if points {
            ds.patches_of(u)?.start as usize
        } else {
            u as usize
        })
    };
    let unit_shards: Vec<usize> = units
        .iter()
        .map(|&u| ds.shard_of(first_patch(u)?))
        .collect::<Result<_>>()?;
    let needed = distinct_sorted(&unit_shards);
    let mut shards = Vec::with_capacity(needed.len());
    for &s in &needed {
        let entry = match resident.get(&s) {
            Some(r) => Arc::clone(r),
            None => load(setup, s)?,
        };
        shards.push((s, entry));
    }
    // Keep exactly this step's shards; steps in flight hold their own.
    resident.clear();
    resident.extend(shards.iter().map(|(s, r)| (*s, Arc::clone(r))));
    let (labels, indices) = if points {
        let views = point_views(setup, &units, &unit_shards, &shards)?;
        (Some(units), views)
    } else {
        (None, units)
    };
    Ok(Job {
        step,
        labels,
        indices,
        shards,
    })
}

/// The distinct values of `shards`, sorted. A step usually reads a few shards (a block's),
/// where a short list searched on each change of value beats sorting the step; past
/// `SHORT_LIST` values it sorts.
fn distinct_sorted(shards: &[usize]) -> Vec<usize> {
    const SHORT_LIST: usize = 16;
    let mut distinct: Vec<usize> = Vec::new();
    let mut last = None;
    for &s in shards {
        if last != Some(s) && !distinct.contains(&s) {
            if distinct.len() == SHORT_LIST {
                distinct = shards.to_vec();
                distinct.sort_unstable();
                distinct.dedup();
                return distinct;
            }
            distinct.push(s);
        }
        last = Some(s);
    }
    distinct.sort_unstable();
    distinct
}

/// The resident shard holding index `i`: `shards` is sorted by shard, hence by first index,
/// and holds every shard its step's indices fall in (load_step), so it is the last one
/// starting at or before `i`.
fn resident_of(shards: &[(usize, Arc<Resident>)], i: u32) -> &Resident {
    let at = shards.partition_point(|(_, r)| r.first <= i);
    &shards[at.checked_sub(1).expect("the step's shards are loaded")].1
}

/// A patch stream's labels, from the resident shards' label tables.
fn patch_labels(indices: &[u32], shards: &[(usize, Arc<Resident>)]) -> Vec<u32> {
    indices
        .iter()
        .map(|&i| {
            let r = resident_of(shards, i);
            r.labels[(i - r.first) as usize]
        })
        .collect()
}

/// Maps shard `s` for this pipeline, counting it as resident.
fn load(setup: &Setup, s: usize) -> Result<Arc<Resident>> {
    let ds = &setup.dataset;
    let columns = if setup.keep_mapped {
        ds.kept_shard(s)?
    } else {
        ds.load_shard(s)?
    };
    let range = ds.shard_range(s)?;
    let first = range.start;
    // A patch stream labels every index; a point stream's units are labels already.
    let labels = if setup.is_point_stream() {
        Vec::new()
    } else {
        ds.labels_in(range.start as usize..range.end as usize)?
    };
    let stats = &setup.stats;
    stats.loads.fetch_add(1, Ordering::Relaxed);
    let now = stats.resident.fetch_add(1, Ordering::Relaxed) + 1;
    stats.peak_resident.fetch_max(now, Ordering::Relaxed);
    Ok(Arc::new(Resident {
        columns,
        first,
        labels,
        stats: Arc::clone(stats),
    }))
}

/// A point stream's step: each label's k views (from its shard's image ids), patch-major.
fn point_views(
    setup: &Setup,
    labels: &[u32],
    label_shards: &[usize],
    shards: &[(usize, Arc<Resident>)],
) -> Result<Vec<u32>> {
    let ds = &setup.dataset;
    let o = setup.plan.order().options();
    let k = o.views as usize;
    let mut indices = vec![0u32; labels.len() * k];
    for (i, (&label, &s)) in labels.iter().zip(label_shards).enumerate() {
        let patches: Vec<u32> = ds.patches_of(label)?.collect();
        // Invariant: load_step loaded the shard of every label's first patch, and a label's
        // patches never straddle shards (SPEC.md §3.2).
        let (_, r) = shards.iter().find(|(n, _)| *n == s).expect("loaded");
        let images: Vec<u32> = patches
            .iter()
            .map(|&p| r.columns.meta_of((p - r.first) as usize).image_id)
            .collect();
        let epoch = setup.plan.order().epoch();
        let views = views_of(&patches, &images, k, o.view_mode, o.seed, epoch, label);
        for (j, v) in views.into_iter().enumerate() {
            indices[j * labels.len() + i] = v;
        }
    }
    Ok(indices)
}

/// Decode thread: each job's pixels gathered (in parallel) into its batch.
fn decode_loop(setup: &Setup, jobs: &Receiver<Result<Job>>, out: &SyncSender<Result<StreamBatch>>) {
    for job in jobs {
        let batch = job.and_then(|job| setup.on_pool(|| decode(setup, job)));
        let failed = batch.is_err();
        if out.send(batch).is_err() || failed {
            return;
        }
    }
}

fn decode(setup: &Setup, mut job: Job) -> Result<StreamBatch> {
    // A patch stream's label lookups (cache misses into the shards' label tables) run on the
    // pool beside the pixels, not before them.
    let given = job.labels.take();
    let (data, labels) = rayon::join(
        || decode_pixels(setup, &job),
        || given.unwrap_or_else(|| patch_labels(&job.indices, &job.shards)),
    );
    Ok(StreamBatch {
        epoch: setup.plan.order().epoch(),
        step: job.step,
        labels,
        indices: job.indices,
        data: data?,
    })
}

fn decode_pixels(setup: &Setup, job: &Job) -> Result<BatchData> {
    let source = |i: u32| -> Result<&[u8; PATCH_BYTES]> {
        let r = resident_of(&job.shards, i);
        Ok(r.columns.pixels_of((i - r.first) as usize))
    };
    let n = job.indices.len();
    Ok(match setup.decode {
        Decode::U8 => {
            let mut out = setup.buffer_u8(n * PATCH_BYTES);
            gather_from(source, &job.indices, &mut out)?;
            BatchData::U8(out)
        }
        Decode::F32 { size, normalize } => {
            let mut out = setup.buffer_f32(n * size * size);
            gather_f32_from(source, &job.indices, size, normalize, &mut out)?;
            BatchData::F32(out)
        }
    })
}

#[cfg(test)]
mod tests {
    use super::distinct_sorted;
    use crate::rng::SplitMix64;

    #[test]
    fn distinct_sorted_is_sort_and_dedup() {
        let mut rng = SplitMix64::new(3);
        // Few values (the short list) and many (the sort past it), runs and no runs.
        for (len, values) in [
            (0, 1),
            (1, 1),
            (50, 3),
            (1024, 8),
            (300, 16),
            (300, 17),
            (999, 400),
        ] {
            let shards: Vec<usize> = (0..len)
                .map(|_| (rng.next_u64() % values) as usize * 7)
                .collect();
            let mut want = shards.clone();
            want.sort_unstable();
            want.dedup();
            assert_eq!(distinct_sorted(&shards), want, "{len} of {values} values");
        }
    }
}
