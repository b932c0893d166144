//! The `grpc.health.v1` status of the server (overall `""` and `vln.v1.Navigator`), driven by
//! its state rather than set once: SERVING while the server is not draining and at least one
//! compute thread can take a batch; NOT_SERVING from the moment shutdown begins, and while
//! every compute thread is dead or stuck in one batched call for longer than
//! `--compute-stall-timeout`. The watcher ([`watch_compute`]) checks the compute threads every
//! `--health-check-interval`, starts a dead thread again, and turns the status back to
//! SERVING once a thread can take batches again.

use std::pin::Pin;
use std::sync::Arc;
use std::time::Duration;

use tokio::sync::{mpsc, watch, Mutex};
use tokio_stream::wrappers::ReceiverStream;
use tokio_stream::Stream;
use tonic::{Request, Response, Status};
use tonic_health::pb::health_check_response::ServingStatus;
use tonic_health::pb::health_server::{Health as HealthApi, HealthServer};
use tonic_health::pb::{HealthCheckRequest, HealthCheckResponse};

use crate::batcher::Batcher;
use crate::metrics;

/// The services whose status is reported: the whole server and the navigator.
pub const SERVICES: [&str; 2] = ["", "vln.v1.Navigator"];

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct State {
    draining: bool,
    compute_ok: bool,
}

impl State {
    fn status(self) -> ServingStatus {
        if self.draining || !self.compute_ok {
            ServingStatus::NotServing
        } else {
            ServingStatus::Serving
        }
    }
}

/// The health status and what it is made of.
pub struct Health {
    status: watch::Sender<ServingStatus>,
    state: Mutex<State>,
    stop: watch::Receiver<bool>,
}

impl Health {
    /// SERVING (the compute threads are running, the server is not draining). Watch streams
    /// end when `stop` turns true, so that they do not hold the server open at shutdown.
    pub fn new(stop: watch::Receiver<bool>) -> Arc<Self> {
        Arc::new(Self {
            status: watch::Sender::new(ServingStatus::Serving),
            state: Mutex::new(State {
                draining: false,
                compute_ok: true,
            }),
            stop,
        })
    }

    /// The `grpc.health.v1.Health` service over this status.
    pub fn service(self: &Arc<Self>) -> HealthServer<HealthService> {
        HealthServer::new(HealthService {
            health: self.clone(),
        })
    }

    /// The status now.
    pub fn status(&self) -> ServingStatus {
        *self.status.borrow()
    }

    /// Shutdown began: NOT_SERVING from now on.
    pub async fn drain(&self) {
        let mut state = self.state.lock().await;
        state.draining = true;
        self.status.send_replace(state.status());
    }

    /// The compute threads can (or cannot) take batches.
    pub async fn compute(&self, ok: bool) {
        let mut state = self.state.lock().await;
        state.compute_ok = ok;
        self.status.send_if_modified(|s| {
            let new = state.status();
            std::mem::replace(s, new) != new
        });
    }
}

/// `grpc.health.v1.Health`: `Check` answers the status of `""` or `vln.v1.Navigator`
/// (NOT_FOUND for another name); `Watch` sends it and every change until shutdown (an unknown
/// name gets SERVICE_UNKNOWN).
pub struct HealthService {
    health: Arc<Health>,
}

fn reply(status: ServingStatus) -> HealthCheckResponse {
    HealthCheckResponse {
        status: status as i32,
    }
}

#[tonic::async_trait]
impl HealthApi for HealthService {
    async fn check(
        &self,
        request: Request<HealthCheckRequest>,
    ) -> Result<Response<HealthCheckResponse>, Status> {
        let service = &request.get_ref().service;
        if !SERVICES.contains(&service.as_str()) {
            return Err(Status::not_found(format!(
                "service: {service:?} is not served here; ask \"\" (the server) or \"vln.v1.Navigator\""
            )));
        }
        Ok(Response::new(reply(self.health.status())))
    }

    type WatchStream =
        Pin<Box<dyn Stream<Item = Result<HealthCheckResponse, Status>> + Send + 'static>>;

    async fn watch(
        &self,
        request: Request<HealthCheckRequest>,
    ) -> Result<Response<Self::WatchStream>, Status> {
        let known = SERVICES.contains(&request.get_ref().service.as_str());
        let mut status = self.health.status.subscribe();
        let mut stop = self.health.stop.clone();
        let (tx, rx) = mpsc::channel(4);
        tokio::spawn(async move {
            let first = if known {
                *status.borrow_and_update()
            } else {
                ServingStatus::ServiceUnknown
            };
            if tx.send(Ok(reply(first))).await.is_err() {
                return;
            }
            loop {
                tokio::select! {
                    // A status change that is ready goes out before the end of the stream, so a
                    // watcher sees NOT_SERVING when the drain begins, whatever the timing.
                    biased;
                    changed = status.changed(), if known => {
                        if changed.is_err() {
                            return;
                        }
                        let now = *status.borrow_and_update();
                        if tx.send(Ok(reply(now))).await.is_err() {
                            return;
                        }
                    }
                    () = crate::service::stopped(&mut stop) => {
                        if known && status.has_changed().unwrap_or(false) {
                            let now = *status.borrow_and_update();
                            let _ = tx.send(Ok(reply(now))).await;
                        }
                        let _ = tx
                            .send(Err(Status::unavailable("the server is shutting down")))
                            .await;
                        return;
                    }
                    () = tx.closed() => return,
                }
            }
        });
        Ok(Response::new(Box::pin(ReceiverStream::new(rx))))
    }
}

/// Checks the compute threads every `interval` until `stop` turns true: reports them to
/// `health`, and starts a thread again in the slot of each one that died (so the status
/// turns back to SERVING at the next check, if the new thread runs).
pub async fn watch_compute<I: Send + Sync + 'static>(
    health: Arc<Health>,
    batcher: Batcher<I>,
    interval: Duration,
    stall: Duration,
    mut stop: watch::Receiver<bool>,
) {
    let mut ticker = tokio::time::interval(interval);
    ticker.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let mut was_ok = true;
    loop {
        tokio::select! {
            _ = ticker.tick() => {}
            _ = stop.changed() => {}
        }
        if *stop.borrow() {
            return;
        }
        let h = batcher.health(stall);
        let ok = h.serving();
        metrics::compute_health(h.alive, ok);
        if ok != was_ok {
            if ok {
                tracing::info!(
                    alive = h.alive,
                    threads = h.threads,
                    "compute threads are back: health SERVING"
                );
            } else {
                tracing::error!(
                    alive = h.alive,
                    threads = h.threads,
                    stalled = h.stalled,
                    stall_timeout_s = stall.as_secs_f64(),
                    "no compute thread can take a batch (dead, or stuck in one call past \
                     --compute-stall-timeout): health NOT_SERVING"
                );
            }
            was_ok = ok;
        }
        health.compute(ok).await;
        if h.alive < h.threads {
            match batcher.revive() {
                Ok(0) => {}
                Ok(n) => tracing::warn!(started = n, "compute threads died; started again"),
                Err(e) => {
                    tracing::error!(error = %e, "a dead compute thread could not be started again")
                }
            }
        }
    }
}
