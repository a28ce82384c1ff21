//! A write section: taken by one thread in one call and released in
//! another (`begin` … `commit`/`abort`), its writes buffered until the
//! commit. Writes from the owning thread join its buffer; a write from any
//! other thread waits until the section ends. A write outside any section
//! is a section of its own.

use std::sync::{Condvar, Mutex, PoisonError};
use std::thread::ThreadId;

use super::{StoreError, Write};

struct Open {
    owner: ThreadId,
    writes: Vec<Write>,
}

/// The section lock and its buffer.
#[derive(Default)]
pub struct Section {
    open: Mutex<Option<Open>>,
    free: Condvar,
}

impl Section {
    /// Waits until no section is open, then opens one for this thread.
    ///
    /// # Errors
    /// This thread holds the section already (a nested begin: a bug).
    pub fn begin(&self) -> Result<(), StoreError> {
        let me = std::thread::current().id();
        let mut open = self.open.lock().unwrap_or_else(PoisonError::into_inner);
        loop {
            match &*open {
                None => break,
                Some(o) if o.owner == me => {
                    return Err(StoreError::Engine("a write section was begun twice on one thread".into()))
                }
                Some(_) => open = self.free.wait(open).unwrap_or_else(PoisonError::into_inner),
            }
        }
        *open = Some(Open { owner: me, writes: Vec::new() });
        Ok(())
    }

    /// Whether this thread holds the section.
    pub fn held(&self) -> bool {
        let me = std::thread::current().id();
        self.open.lock().unwrap_or_else(PoisonError::into_inner).as_ref().is_some_and(|o| o.owner == me)
    }

    /// Adds writes to this thread's section.
    ///
    /// # Errors
    /// This thread holds no section.
    pub fn push(&self, writes: Vec<Write>) -> Result<(), StoreError> {
        let me = std::thread::current().id();
        match self.open.lock().unwrap_or_else(PoisonError::into_inner).as_mut() {
            Some(o) if o.owner == me => {
                o.writes.extend(writes);
                Ok(())
            }
            _ => Err(StoreError::Engine("a write outside its section".into())),
        }
    }

    /// The section's writes, the section still held (its commit runs now).
    ///
    /// # Errors
    /// This thread holds no section.
    pub fn take(&self) -> Result<Vec<Write>, StoreError> {
        let me = std::thread::current().id();
        match self.open.lock().unwrap_or_else(PoisonError::into_inner).as_mut() {
            Some(o) if o.owner == me => Ok(std::mem::take(&mut o.writes)),
            _ => Err(StoreError::Engine("commit without a write section".into())),
        }
    }

    /// Ends this thread's section (after its commit, or to abort it).
    pub fn end(&self) {
        let me = std::thread::current().id();
        let mut open = self.open.lock().unwrap_or_else(PoisonError::into_inner);
        if open.as_ref().is_some_and(|o| o.owner == me) {
            *open = None;
            self.free.notify_all();
        }
    }

    /// Runs `plan` in this thread's section, or in a section of its own
    /// committed by `commit` when this thread holds none.
    ///
    /// # Errors
    /// The plan's, or the commit's.
    pub fn write<T>(
        &self,
        begin: impl FnOnce() -> Result<(), StoreError>,
        plan: impl FnOnce() -> Result<(Vec<Write>, T), StoreError>,
        commit: impl FnOnce() -> Result<(), StoreError>,
    ) -> Result<T, StoreError> {
        if self.held() {
            let (writes, out) = plan()?;
            self.push(writes)?;
            return Ok(out);
        }
        begin()?;
        let planned = plan().and_then(|(writes, out)| self.push(writes).map(|()| out));
        match planned {
            Ok(out) => commit().map(|()| out),
            Err(e) => {
                self.end();
                Err(e)
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::super::Tree;
    use super::*;
    use std::sync::Arc;

    fn w(k: u8) -> Write {
        Write { tree: Tree::Meta, key: vec![k], value: Some(vec![k]) }
    }

    #[test]
    fn a_section_buffers_its_writes_and_blocks_other_threads_until_it_ends() {
        let s = Arc::new(Section::default());
        s.begin().unwrap();
        s.push(vec![w(1)]).unwrap();
        assert!(s.begin().is_err(), "nested begin on one thread");
        let other = Arc::clone(&s);
        let (tx, rx) = std::sync::mpsc::channel();
        let t = std::thread::spawn(move || {
            assert!(other.push(vec![w(9)]).is_err(), "another thread's write is not the section's");
            other.begin().unwrap();
            tx.send(()).unwrap();
            other.end();
        });
        assert!(rx.recv_timeout(std::time::Duration::from_millis(100)).is_err(), "the other thread waits");
        assert_eq!(s.take().unwrap(), vec![w(1)]);
        s.end();
        rx.recv_timeout(std::time::Duration::from_secs(5)).expect("it begins once the section ends");
        t.join().unwrap();
    }
}
