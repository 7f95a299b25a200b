//! Stereo pairing by header stamp, streaming: each side's messages wait in a short queue until
//! both streams have moved far enough past them that no closer partner can still arrive.
//!
//! A left and a right image pair when their stamps differ by at most the allowed skew and each
//! is the other's nearest candidate; an image with no such partner is dropped and counted.
//! Each topic's messages are assumed to arrive in stamp order (late ones are still slotted in).

use std::collections::VecDeque;

/// One image message waiting for its partner.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Stamped {
    /// Header stamp, nanoseconds.
    pub stamp_ns: i64,
    /// Receive time, nanoseconds.
    pub log_time_ns: u64,
    /// Position of the message on its topic.
    pub index: u64,
    /// The serialised message.
    pub data: Vec<u8>,
}

/// A decided pair: left, right.
pub type Pair = (Stamped, Stamped);

/// Most messages one side may hold before its oldest is decided regardless (a stream whose
/// partner never publishes must not fill memory).
const MAX_QUEUE: usize = 64;

/// Left = 0, right = 1.
#[derive(Debug)]
pub struct Pairer {
    skew_ns: i64,
    queues: [VecDeque<Stamped>; 2],
    latest: [Option<i64>; 2],
    unpaired: [u64; 2],
}

impl Pairer {
    /// Pair stamps at most `skew_ns` apart.
    pub fn new(skew_ns: i64) -> Self {
        Self {
            skew_ns: skew_ns.max(0),
            queues: [VecDeque::new(), VecDeque::new()],
            latest: [None, None],
            unpaired: [0, 0],
        }
    }

    /// Add a message of `side` (0 = left, 1 = right); returns the pairs this decides, in
    /// stamp order.
    pub fn push(&mut self, side: usize, item: Stamped) -> Vec<Pair> {
        let side = side.min(1);
        let t = item.stamp_ns;
        let q = &mut self.queues[side];
        let at = q.partition_point(|m| m.stamp_ns <= t);
        q.insert(at, item);
        self.latest[side] = Some(self.latest[side].map_or(t, |l| l.max(t)));
        self.decide(false)
    }

    /// Decide everything still waiting (end of the stream).
    pub fn finish(&mut self) -> Vec<Pair> {
        self.decide(true)
    }

    /// Images dropped without a partner: (left, right).
    pub fn unpaired(&self) -> (u64, u64) {
        (self.unpaired[0], self.unpaired[1])
    }

    /// The oldest stamp still waiting.
    pub fn earliest_waiting(&self) -> Option<i64> {
        let f = |q: &VecDeque<Stamped>| q.front().map(|m| m.stamp_ns);
        match (f(&self.queues[0]), f(&self.queues[1])) {
            (Some(a), Some(b)) => Some(a.min(b)),
            (a, b) => a.or(b),
        }
    }

    /// Whether both streams have moved far enough past `t` (or a queue overflows).
    fn decidable(&self, t: i64) -> bool {
        let horizon = t.saturating_add(2 * self.skew_ns);
        self.latest.iter().all(|l| l.is_some_and(|l| l > horizon))
            || self.queues.iter().any(|q| q.len() > MAX_QUEUE)
    }

    fn decide(&mut self, last: bool) -> Vec<Pair> {
        let mut pairs = Vec::new();
        loop {
            let fronts = [
                self.queues[0].front().map(|m| m.stamp_ns),
                self.queues[1].front().map(|m| m.stamp_ns),
            ];
            let side = match fronts {
                [Some(a), Some(b)] => usize::from(b < a),
                [Some(_), None] => 0,
                [None, Some(_)] => 1,
                [None, None] => break,
            };
            let t = fronts[side].unwrap_or_default();
            if !last && !self.decidable(t) {
                break;
            }
            let other = 1 - side;
            // Every waiting message of the other side is at or after `t`: its front is nearest.
            let partner = self.queues[other].front().map(|m| m.stamp_ns);
            let matched = partner.filter(|&p| {
                let d = p - t;
                // Not when a later message of this side is nearer to the partner.
                let closer = self.queues[side]
                    .iter()
                    .skip(1)
                    .any(|m| (m.stamp_ns - p).abs() < d);
                d <= self.skew_ns && !closer
            });
            let x = self.queues[side].pop_front();
            match (matched, x) {
                (Some(_), Some(x)) => {
                    if let Some(y) = self.queues[other].pop_front() {
                        pairs.push(if side == 0 { (x, y) } else { (y, x) });
                    }
                }
                (None, Some(_)) => self.unpaired[side] += 1,
                (_, None) => break,
            }
        }
        pairs
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn m(stamp_ms: i64) -> Stamped {
        Stamped {
            stamp_ns: stamp_ms * 1_000_000,
            log_time_ns: 0,
            index: 0,
            data: Vec::new(),
        }
    }

    fn run(left: &[i64], right: &[i64], skew_ms: i64) -> (Vec<(i64, i64)>, (u64, u64)) {
        let mut p = Pairer::new(skew_ms * 1_000_000);
        let mut events: Vec<(i64, usize)> = left.iter().map(|&t| (t, 0)).collect();
        events.extend(right.iter().map(|&t| (t, 1)));
        events.sort();
        let mut pairs = Vec::new();
        for (t, side) in events {
            pairs.extend(p.push(side, m(t)));
        }
        pairs.extend(p.finish());
        let ms: Vec<(i64, i64)> = pairs
            .iter()
            .map(|(l, r)| (l.stamp_ns / 1_000_000, r.stamp_ns / 1_000_000))
            .collect();
        (ms, p.unpaired())
    }

    #[test]
    fn pairs_within_skew_and_counts_the_rest() {
        let (pairs, unpaired) = run(&[0, 100, 200, 300], &[2, 108, 199, 400], 5);
        assert_eq!(pairs, vec![(0, 2), (200, 199)]);
        assert_eq!(unpaired, (2, 2));
    }

    #[test]
    fn nearest_partner_wins_at_high_rate() {
        // 4 ms apart with 5 ms skew: 0 could pair with 4, but 4 is exactly left 4's partner.
        let (pairs, unpaired) = run(&[0, 4, 8], &[4, 8], 5);
        assert_eq!(pairs, vec![(4, 4), (8, 8)]);
        assert_eq!(unpaired, (1, 0));
    }

    #[test]
    fn a_silent_partner_stream_does_not_fill_memory() {
        let mut p = Pairer::new(5_000_000);
        for i in 0..1000 {
            assert!(p.push(0, m(i * 10)).is_empty());
            assert!(p.queues[0].len() <= MAX_QUEUE + 1);
        }
        assert!(p.finish().is_empty());
        assert_eq!(p.unpaired(), (1000, 0));
    }
}
