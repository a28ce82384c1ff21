//! A fair share of the matching work (issue 26): localisations run on at
//! most `workers` threads at once (the cores: more would only share them;
//! a scan-sized job on the async worker that admitted it, a larger one on
//! the blocking pool — `Settings::inline_max_objects`), and what waits is
//! served round-robin by client — a client being its verified key
//! ([`super::auth::ClientKey`]: a checked token, else the peer address). A
//! client within its share (`max_per_client` jobs admitted, running or
//! waiting) is admitted while fewer than twice
//! `max_admitted` are (the memory bound); beyond its share only while fewer
//! than `max_admitted` are — capacity no one else is using. A client alone
//! may thus use it all, and a newcomer still gets in and is served in its
//! turn: one connection sending 512-object queries as fast as it can makes
//! another client's query wait for one job per busy client, not for the
//! whole queue. Refused requests are answered "overloaded" at once.

use std::collections::{HashMap, VecDeque};
use std::sync::{Arc, Mutex};

use tokio::sync::oneshot;

use crate::per_key::PerKey;

use crate::error::ServiceError;

/// The gate every localisation passes.
pub struct FairGate {
    state: Mutex<State>,
    workers: usize,
    max_admitted: usize,
    max_per_client: usize,
}

#[derive(Default)]
struct State {
    running: usize,
    admitted: usize,
    per_client: PerKey<String>,
    /// Each client's waiting jobs, first come first served…
    waiting: HashMap<String, VecDeque<oneshot::Sender<Slot>>>,
    /// …and the clients with waiting jobs, in turn.
    turn: VecDeque<String>,
}

/// An admitted job (running or waiting); dropping it gives its place back.
pub struct Ticket {
    gate: Arc<FairGate>,
    client: String,
}

/// A running job's worker; dropping it hands the worker to the next client in turn.
pub struct Slot {
    /// `None` once handed on.
    gate: Option<Arc<FairGate>>,
}

impl FairGate {
    /// `workers` jobs at once; `max_admitted` in all and `max_per_client`
    /// per client, running or waiting.
    pub fn new(workers: usize, max_admitted: usize, max_per_client: usize) -> Arc<FairGate> {
        Arc::new(FairGate {
            state: Mutex::new(State::default()),
            workers: workers.max(1),
            max_admitted,
            max_per_client: max_per_client.max(1),
        })
    }

    /// Admits a job of `client`, or refuses it when the gate or the
    /// client's share is full.
    ///
    /// # Errors
    /// [`ServiceError::Overloaded`].
    pub fn admit(self: &Arc<Self>, client: &str) -> Result<Ticket, ServiceError> {
        let mut s = self.state.lock().expect("fair gate lock");
        let mine = s.per_client.get(client);
        let room = if mine < self.max_per_client { 2 * self.max_admitted } else { self.max_admitted };
        if s.admitted >= room {
            metrics::counter!("objloc_fair_share_refused_total").increment(1);
            return Err(ServiceError::Overloaded(self.max_admitted));
        }
        s.admitted += 1;
        s.per_client.add(client.to_string());
        Ok(Ticket { gate: Arc::clone(self), client: client.to_string() })
    }

    /// Waits for a worker for `ticket`'s job, in its client's turn.
    ///
    /// # Errors
    /// [`ServiceError::Internal`] if the gate dropped the wait (never in
    /// practice: a waiting sender is only dropped with its receiver's turn).
    pub async fn run(self: &Arc<Self>, ticket: &Ticket) -> Result<Slot, ServiceError> {
        let rx = {
            let mut s = self.state.lock().expect("fair gate lock");
            if s.running < self.workers {
                s.running += 1;
                return Ok(Slot { gate: Some(Arc::clone(self)) });
            }
            let (tx, rx) = oneshot::channel();
            let queue = s.waiting.entry(ticket.client.clone()).or_default();
            queue.push_back(tx);
            if queue.len() == 1 {
                s.turn.push_back(ticket.client.clone());
            }
            rx
        };
        // A job abandoned while it waits (its caller gone) drops its
        // receiver: the worker goes to the next in turn instead.
        rx.await.map_err(|_| ServiceError::Internal("the fair gate dropped a waiting job".into()))
    }

    /// Jobs running and admitted now.
    pub fn load(&self) -> (usize, usize) {
        let s = self.state.lock().expect("fair gate lock");
        (s.running, s.admitted)
    }
}

impl Drop for Ticket {
    fn drop(&mut self) {
        let mut s = self.gate.state.lock().expect("fair gate lock");
        s.admitted -= 1;
        s.per_client.remove(&self.client);
    }
}

impl Drop for Slot {
    fn drop(&mut self) {
        let Some(gate) = self.gate.take() else { return };
        loop {
            let next = {
                let mut s = gate.state.lock().expect("fair gate lock");
                let Some(client) = s.turn.pop_front() else {
                    s.running -= 1;
                    return;
                };
                let queue = s.waiting.get_mut(&client).expect("a client in turn waits");
                let tx = queue.pop_front().expect("a client in turn has a job");
                if queue.is_empty() {
                    s.waiting.remove(&client);
                } else {
                    s.turn.push_back(client);
                }
                tx
            };
            // The worker passes on as a slot; a receiver gone returns it,
            // and the next in turn gets it (without recursion, the lock free).
            match next.send(Slot { gate: Some(Arc::clone(&gate)) }) {
                Ok(()) => return,
                Err(mut returned) => returned.gate = None,
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[tokio::test]
    async fn a_busy_client_holds_its_share_and_others_go_in_turn() {
        let gate = FairGate::new(1, 4, 2);
        // The hog alone may fill the gate: one running, three waiting…
        let hog: Vec<Ticket> = (0..4).map(|_| gate.admit("hog").unwrap()).collect();
        assert!(matches!(gate.admit("hog"), Err(ServiceError::Overloaded(_))), "beyond its share, the gate full");
        let running = gate.run(&hog[0]).await.unwrap();
        let order = Arc::new(Mutex::new(Vec::new()));
        let mut waits = Vec::new();
        for (i, t) in hog.into_iter().enumerate().skip(1) {
            let (gate, order) = (Arc::clone(&gate), Arc::clone(&order));
            waits.push(tokio::spawn(async move {
                let slot = gate.run(&t).await.unwrap();
                order.lock().unwrap().push(format!("hog{i}"));
                drop(slot);
            }));
            tokio::task::yield_now().await;
        }
        // …and a newcomer within its share still gets in, and its turn comes.
        let victim = gate.admit("victim").unwrap();
        let (g, o) = (Arc::clone(&gate), Arc::clone(&order));
        waits.push(tokio::spawn(async move {
            let slot = g.run(&victim).await.unwrap();
            o.lock().unwrap().push("victim".to_string());
            drop(slot);
        }));
        tokio::task::yield_now().await;
        drop(running);
        for w in waits {
            w.await.unwrap();
        }
        let order = order.lock().unwrap().clone();
        assert_eq!(order[..2], ["hog1".to_string(), "victim".to_string()], "the victim's turn comes second: {order:?}");
        assert_eq!(gate.load(), (0, 0));
    }

    #[tokio::test]
    async fn an_abandoned_wait_passes_its_worker_on() {
        let gate = FairGate::new(1, 8, 8);
        let (a, b, c) = (gate.admit("a").unwrap(), gate.admit("b").unwrap(), gate.admit("c").unwrap());
        let running = gate.run(&a).await.unwrap();
        let gone = tokio::time::timeout(std::time::Duration::from_millis(10), gate.run(&b)).await;
        assert!(gone.is_err(), "b waits, then its caller gives up");
        drop(b);
        let g = Arc::clone(&gate);
        let waiting = tokio::spawn(async move { g.run(&c).await.map(|_| ()) });
        tokio::task::yield_now().await;
        drop(running);
        waiting.await.unwrap().unwrap();
        drop(a);
        assert_eq!(gate.load(), (0, 0));
    }
}
