//! Data-parallel training on N worker threads (`--threads N`).
//!
//! Each worker is a one-thread rayon pool: the candle and vln-model kernels that use rayon run
//! inline on their worker instead of competing for one shared pool, and the process runs with
//! `RAYON_NUM_THREADS=1`, so candle's matrix products and element-wise kernels do not split
//! themselves either. A batch is cut into N shards of about equal work (the trainer balances
//! them by path length); every worker walks and differentiates its own shard with its own
//! random stream, and the per-shard gradients are summed per variable **in shard order**, so a
//! run is reproducible bit for bit for a given N. The gradient sum, its norm and AdamW split
//! large variables over threads element-wise and evaluation batches are spread over the
//! workers; each element or batch is computed exactly as on one thread, so those results do
//! not depend on N at all.

use candle_core::backprop::GradStore;
use candle_core::{Tensor, Var};

use crate::error::{Result, TrainError};

/// N one-thread worker pools.
pub struct Workers {
    pools: Vec<rayon::ThreadPool>,
}

impl std::fmt::Debug for Workers {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Workers")
            .field("threads", &self.pools.len())
            .finish()
    }
}

impl Workers {
    /// `n` workers (at least one).
    pub fn new(n: usize) -> Result<Self> {
        let pools = (0..n.max(1))
            .map(|k| {
                rayon::ThreadPoolBuilder::new()
                    .num_threads(1)
                    .thread_name(move |_| format!("vln-train-worker-{k}"))
                    .build()
                    .map_err(|e| TrainError::Config(format!("threads: worker {k}: {e}")))
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(Workers { pools })
    }

    /// The number of workers.
    pub fn len(&self) -> usize {
        self.pools.len()
    }

    /// Always false: there is at least one worker.
    pub fn is_empty(&self) -> bool {
        self.pools.is_empty()
    }

    /// Runs `f(k, &mut items[k])` on worker `k` for every item (at most one per worker), all at
    /// once, and returns the results in item order. A panic in a worker is re-raised here.
    pub fn run<T: Send, R: Send>(
        &self,
        items: &mut [T],
        f: impl Fn(usize, &mut T) -> R + Sync,
    ) -> Vec<R> {
        assert!(
            items.len() <= self.pools.len(),
            "{} items for {} workers",
            items.len(),
            self.pools.len()
        );
        let f = &f;
        std::thread::scope(|s| {
            let handles: Vec<_> = items
                .iter_mut()
                .zip(&self.pools)
                .enumerate()
                .map(|(k, (item, pool))| s.spawn(move || pool.install(|| f(k, item))))
                .collect();
            handles
                .into_iter()
                .map(|h| h.join().unwrap_or_else(|e| std::panic::resume_unwind(e)))
                .collect()
        })
    }

    /// Computes `f(i)` for every `i < weights.len()`, the indices split across the workers by a
    /// fixed greedy partition on `weights` (heaviest first, to the least loaded worker), and
    /// returns the results in index order. Each result is computed exactly as on one thread.
    pub fn map_indices<R: Send>(&self, weights: &[usize], f: impl Fn(usize) -> R + Sync) -> Vec<R> {
        let mut groups = partition(weights, self.len());
        groups.retain(|g| !g.is_empty());
        let outs = self.run(&mut groups, |_, group| {
            group.iter().map(|&i| (i, f(i))).collect::<Vec<_>>()
        });
        let mut slots: Vec<Option<R>> = (0..weights.len()).map(|_| None).collect();
        for (i, r) in outs.into_iter().flatten() {
            slots[i] = Some(r);
        }
        slots
            .into_iter()
            .map(|r| r.expect("every index computed"))
            .collect()
    }
}

/// The indices `0..weights.len()` in `n` groups: heaviest first, each to the group with the
/// least total weight so far (the lowest group on ties). Deterministic.
pub fn partition(weights: &[usize], n: usize) -> Vec<Vec<usize>> {
    let n = n.max(1);
    let mut order: Vec<usize> = (0..weights.len()).collect();
    order.sort_by(|&a, &b| weights[b].cmp(&weights[a]).then(a.cmp(&b)));
    let mut groups: Vec<Vec<usize>> = vec![Vec::new(); n];
    let mut load = vec![0usize; n];
    for i in order {
        let k = (0..n).min_by_key(|&k| (load[k], k)).unwrap_or(0);
        load[k] += weights[i].max(1);
        groups[k].push(i);
    }
    for g in &mut groups {
        g.sort_unstable();
    }
    groups
}

/// Elements per block of the sums of squares (fixed, so the norm does not depend on the
/// number of threads).
const NORM_BLOCK: usize = 1 << 14;

/// Elements below which a variable is summed on the calling thread alone (in practice only the
/// word-embedding table is split).
const SPLIT_MIN: usize = 1 << 20;

/// The per-variable sum of the shards' gradients (added in shard order, `((g0 + g1) + g2)..`
/// in f32 as candle adds them) and the global norm of that sum (per-block sums of squares in
/// f64, added in block and variable order: the same for any number of threads). Large
/// variables are split over `threads`.
pub fn sum_gradients(
    threads: usize,
    vars: &[Var],
    stores: &[GradStore],
) -> Result<(Vec<Option<Vec<f32>>>, f64)> {
    let mut sums = Vec::with_capacity(vars.len());
    let mut squares = 0f64;
    for v in vars {
        let parts: Vec<Tensor> = stores
            .iter()
            .filter_map(|s| s.get(v.as_tensor()).cloned())
            .collect();
        if parts.is_empty() {
            sums.push(None);
            continue;
        }
        let n = v.as_tensor().elem_count();
        let mut out = vec![0f32; n];
        let blocks = n.div_ceil(NORM_BLOCK);
        let mut block_squares = vec![0f64; blocks];
        {
            // Slices of every shard's gradient, read in place.
            let guards: Vec<Tensor> = parts
                .iter()
                .map(|t| t.contiguous())
                .collect::<std::result::Result<_, _>>()?;
            let mut slices: Vec<&[f32]> = Vec::with_capacity(guards.len());
            let storages: Vec<_> = guards.iter().map(|t| t.storage_and_layout()).collect();
            for (storage, layout) in &storages {
                match (&**storage, layout.contiguous_offsets()) {
                    (candle_core::Storage::Cpu(candle_core::CpuStorage::F32(x)), Some((a, b)))
                        if b - a == n =>
                    {
                        slices.push(&x[a..b])
                    }
                    _ => {
                        return Err(TrainError::Config(
                            "gradients must be contiguous f32 tensors on the CPU".into(),
                        ))
                    }
                }
            }
            let work = |first_block: usize, out: &mut [f32], sq: &mut [f64]| {
                let start = first_block * NORM_BLOCK;
                for (b, (o, q)) in out.chunks_mut(NORM_BLOCK).zip(sq.iter_mut()).enumerate() {
                    let (at, len) = (start + b * NORM_BLOCK, o.len());
                    o.copy_from_slice(&slices[0][at..at + len]);
                    for s in &slices[1..] {
                        for (x, y) in o.iter_mut().zip(&s[at..at + len]) {
                            *x += *y;
                        }
                    }
                    *q = o.iter().map(|&x| (x as f64) * (x as f64)).sum();
                }
            };
            if threads <= 1 || n < SPLIT_MIN {
                work(0, &mut out, &mut block_squares);
            } else {
                let per = blocks.div_ceil(threads);
                let work = &work;
                std::thread::scope(|sc| {
                    let mut parts = out
                        .chunks_mut(per * NORM_BLOCK)
                        .zip(block_squares.chunks_mut(per))
                        .enumerate();
                    let first = parts.next();
                    for (k, (o, q)) in parts {
                        sc.spawn(move || work(k * per, o, q));
                    }
                    if let Some((_, (o, q))) = first {
                        work(0, o, q);
                    }
                });
            }
        }
        squares += block_squares.iter().sum::<f64>();
        sums.push(Some(out));
    }
    Ok((sums, squares.sqrt()))
}

/// Clips summed gradients to `max_norm` (0: no clipping) as [`crate::optim::clip_grad_norm`]
/// scales them (`g * scale` in f32), and returns them as a gradient store for `vars`.
pub fn clipped_store(
    vars: &[Var],
    sums: Vec<Option<Vec<f32>>>,
    norm: f64,
    max_norm: f64,
) -> Result<GradStore> {
    let scale = (max_norm > 0.0 && norm > max_norm && norm.is_finite())
        .then(|| (max_norm / (norm + 1e-6)) as f32);
    let mut out = GradStore::default();
    for (v, s) in vars.iter().zip(sums) {
        let Some(mut g) = s else { continue };
        if let Some(scale) = scale {
            for x in &mut g {
                *x = *x * scale + 0.0;
            }
        }
        let t = Tensor::from_vec(g, v.as_tensor().shape(), v.as_tensor().device())?;
        out.insert(v.as_tensor(), t);
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn partitions_cover_everything_once() {
        let g = partition(&[5, 1, 9, 3, 3], 2);
        assert_eq!(g, vec![vec![1, 2], vec![0, 3, 4]]);
        let mut all: Vec<usize> = g.concat();
        all.sort_unstable();
        assert_eq!(all, vec![0, 1, 2, 3, 4]);
    }

    #[test]
    fn workers_return_results_in_order_on_their_own_threads() {
        let w = Workers::new(3).unwrap();
        let mut items = vec![10, 20, 30];
        let out = w.run(&mut items, |k, x| {
            *x += 1;
            (
                k,
                rayon::current_num_threads(),
                std::thread::current().name().map(String::from),
            )
        });
        assert_eq!(items, vec![11, 21, 31]);
        for (k, (i, threads, name)) in out.iter().enumerate() {
            assert_eq!(*i, k);
            assert_eq!(*threads, 1, "a worker's rayon calls stay on its own thread");
            assert_eq!(
                name.as_deref(),
                Some(format!("vln-train-worker-{k}").as_str())
            );
        }
        let squares = w.map_indices(&[1, 7, 2, 2, 9], |i| i * i);
        assert_eq!(squares, vec![0, 1, 4, 9, 16]);
    }

    #[test]
    fn summed_and_clipped_gradients_match_the_one_thread_clipping() {
        let dev = Device::Cpu;
        let n = SPLIT_MIN + 5; // split over threads
        let a =
            Var::from_tensor(&Tensor::zeros(n, candle_core::DType::F32, &dev).unwrap()).unwrap();
        let b = Var::from_tensor(&Tensor::new(&[4f32], &dev).unwrap()).unwrap();
        let vars = vec![a.clone(), b.clone()];
        let shard = |k: f32| {
            let w: Vec<f32> = (0..n).map(|i| ((i as f32) * 0.01 + k).sin()).collect();
            let w = Tensor::from_vec(w, n, &dev).unwrap();
            ((a.as_tensor() * &w).unwrap().sum_all().unwrap()
                + (b.as_tensor() * (k as f64 + 1.0))
                    .unwrap()
                    .sum_all()
                    .unwrap())
            .unwrap()
            .backward()
            .unwrap()
        };
        let stores = [shard(0.0), shard(1.0), shard(2.0)];
        let (one, norm_one) = sum_gradients(1, &vars, &stores).unwrap();
        let (three, norm_three) = sum_gradients(3, &vars, &stores).unwrap();
        assert_eq!(one, three, "the sums depend on the threads");
        assert_eq!(norm_one.to_bits(), norm_three.to_bits());
        // the sums are candle's ((g0 + g1) + g2)
        let candle_sum = ((stores[0].get(a.as_tensor()).unwrap()
            + stores[1].get(a.as_tensor()).unwrap())
        .unwrap()
            + stores[2].get(a.as_tensor()).unwrap())
        .unwrap();
        assert_eq!(
            one[0].as_ref().unwrap(),
            &candle_sum.to_vec1::<f32>().unwrap()
        );
        assert_eq!(one[1].as_ref().unwrap(), &vec![6.0]);
        // clipped as the one-thread clipping clips (same scale, same f32 product)
        let mut reference = GradStore::default();
        reference.insert(a.as_tensor(), candle_sum.clone());
        reference.insert(b.as_tensor(), Tensor::new(&[6f32], &dev).unwrap());
        let reference_norm = crate::optim::clip_grad_norm(&vars, &mut reference, 5.0).unwrap();
        assert!((reference_norm - norm_one).abs() < 1e-4 * norm_one);
        let clipped = clipped_store(&vars, one, reference_norm, 5.0).unwrap();
        for v in &vars {
            assert_eq!(
                reference
                    .get(v.as_tensor())
                    .unwrap()
                    .to_vec1::<f32>()
                    .unwrap(),
                clipped
                    .get(v.as_tensor())
                    .unwrap()
                    .to_vec1::<f32>()
                    .unwrap()
            );
        }
    }
}
