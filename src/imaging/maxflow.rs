//! An exact s-t minimum cut of a small-capacity graph by max-flow (Dinic's
//! algorithm), for the graph cuts of [`super::graphcut`].
//!
//! Nodes are numbered from 0; each has a capacity from the source and one to
//! the sink (the data terms of a labelling), and edges join pairs of nodes
//! with a capacity each way (the boundary terms). Capacities are integers, so
//! the cut is exact and reproducible. Before any search, the flow that can go
//! straight from the source through a node to the sink is sent, so every node
//! keeps a terminal capacity on one side only; on image graphs that leaves
//! little for the augmenting paths. Dinic's search runs on an explicit stack,
//! so long paths across an image cannot overflow the call stack.

use std::collections::VecDeque;

/// A graph under construction; [`MaxFlow::solve`] cuts it.
#[derive(Debug, Clone, Default)]
pub struct MaxFlow {
    source: Vec<i64>,
    sink: Vec<i64>,
    edges: Vec<(u32, u32, i64, i64)>,
}

/// The minimum cut: its capacity (the maximum flow) and, per node, whether it
/// lies on the source side.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Cut {
    /// The total capacity of the cut edges.
    pub flow: i64,
    /// `true` for the nodes still reachable from the source in the residual graph.
    pub source_side: Vec<bool>,
}

impl MaxFlow {
    /// A graph of `nodes` nodes with no capacities yet.
    pub fn new(nodes: usize) -> Self {
        Self {
            source: vec![0; nodes],
            sink: vec![0; nodes],
            edges: Vec::new(),
        }
    }

    /// Number of nodes.
    pub fn nodes(&self) -> usize {
        self.source.len()
    }

    /// Adds `from_source` to the capacity of the source's edge into `node` and
    /// `to_sink` to that of its edge to the sink. Negative values count as 0.
    pub fn add_terminals(&mut self, node: usize, from_source: i64, to_sink: i64) {
        self.source[node] += from_source.max(0);
        self.sink[node] += to_sink.max(0);
    }

    /// An edge between `a` and `b` with capacity `ab` from `a` to `b` and `ba`
    /// back. Negative values count as 0; self-loops are ignored.
    pub fn add_edge(&mut self, a: usize, b: usize, ab: i64, ba: i64) {
        if a != b {
            self.edges.push((a as u32, b as u32, ab.max(0), ba.max(0)));
        }
    }

    /// The maximum flow and the minimum cut it proves.
    pub fn solve(self) -> Cut {
        let n = self.nodes();
        let (s, t) = (n, n + 1);
        let mut flow = 0i64;
        let mut arcs: Vec<(u32, u32, i64)> = Vec::with_capacity(2 * self.edges.len() + 2 * n);
        for v in 0..n {
            let through = self.source[v].min(self.sink[v]);
            flow += through;
            let (up, down) = (self.source[v] - through, self.sink[v] - through);
            if up > 0 {
                arcs.push((s as u32, v as u32, up));
                arcs.push((v as u32, s as u32, 0));
            }
            if down > 0 {
                arcs.push((v as u32, t as u32, down));
                arcs.push((t as u32, v as u32, 0));
            }
        }
        for &(a, b, ab, ba) in &self.edges {
            if ab > 0 || ba > 0 {
                arcs.push((a, b, ab));
                arcs.push((b, a, ba));
            }
        }
        let mut residual = Residual::new(n + 2, &arcs);
        flow += residual.dinic(s, t);
        let reach = residual.reachable(s);
        Cut {
            flow,
            source_side: reach[..n].to_vec(),
        }
    }
}

/// The residual graph in compressed rows: the arcs leaving node `u` are
/// `start[u]..start[u + 1]`, and `rev[a]` is the arc paired with `a`.
struct Residual {
    start: Vec<usize>,
    to: Vec<usize>,
    cap: Vec<i64>,
    rev: Vec<usize>,
}

impl Residual {
    /// From arcs listed in pairs (`2k` and `2k + 1` are each other's reverse).
    fn new(nodes: usize, arcs: &[(u32, u32, i64)]) -> Self {
        let mut start = vec![0usize; nodes + 1];
        for &(from, _, _) in arcs {
            start[from as usize + 1] += 1;
        }
        for u in 0..nodes {
            start[u + 1] += start[u];
        }
        let mut fill = start.clone();
        let mut slot = vec![0usize; arcs.len()];
        for (i, &(from, _, _)) in arcs.iter().enumerate() {
            slot[i] = fill[from as usize];
            fill[from as usize] += 1;
        }
        let mut to = vec![0usize; arcs.len()];
        let mut cap = vec![0i64; arcs.len()];
        let mut rev = vec![0usize; arcs.len()];
        for (i, &(_, dest, c)) in arcs.iter().enumerate() {
            to[slot[i]] = dest as usize;
            cap[slot[i]] = c;
            rev[slot[i]] = slot[i ^ 1];
        }
        Self {
            start,
            to,
            cap,
            rev,
        }
    }

    /// BFS levels from `s` over arcs with capacity left; `None` where unreached.
    fn levels(&self, s: usize) -> Vec<Option<u32>> {
        let mut level = vec![None; self.start.len() - 1];
        level[s] = Some(0);
        let mut queue = VecDeque::from([s]);
        while let Some(u) = queue.pop_front() {
            let next = level[u].map(|l| l + 1);
            for a in self.start[u]..self.start[u + 1] {
                let v = self.to[a];
                if self.cap[a] > 0 && level[v].is_none() {
                    level[v] = next;
                    queue.push_back(v);
                }
            }
        }
        level
    }

    /// Nodes reachable from `s` over arcs with capacity left.
    fn reachable(&self, s: usize) -> Vec<bool> {
        self.levels(s).iter().map(Option::is_some).collect()
    }

    /// Augments along shortest paths until `t` is cut off; returns the flow sent.
    fn dinic(&mut self, s: usize, t: usize) -> i64 {
        let mut total = 0;
        loop {
            let mut level = self.levels(s);
            if level[t].is_none() {
                return total;
            }
            let mut next_arc: Vec<usize> = self.start[..self.start.len() - 1].to_vec();
            let mut path: Vec<usize> = Vec::new();
            let mut u = s;
            loop {
                if u == t {
                    let pushed = path.iter().map(|&a| self.cap[a]).min().unwrap_or(0);
                    for &a in &path {
                        self.cap[a] -= pushed;
                        self.cap[self.rev[a]] += pushed;
                    }
                    total += pushed;
                    // Back to the tail of the first arc the push saturated.
                    let k = path.iter().position(|&a| self.cap[a] == 0).unwrap_or(0);
                    path.truncate(k);
                    u = path.last().map_or(s, |&a| self.to[a]);
                    continue;
                }
                let mut advanced = false;
                while next_arc[u] < self.start[u + 1] {
                    let a = next_arc[u];
                    let v = self.to[a];
                    if self.cap[a] > 0 && level[v].is_some() && level[v] == level[u].map(|l| l + 1)
                    {
                        path.push(a);
                        u = v;
                        advanced = true;
                        break;
                    }
                    next_arc[u] += 1;
                }
                if !advanced {
                    if u == s {
                        break;
                    }
                    // A dead end: no path to `t` through `u` in this phase.
                    level[u] = None;
                    let a = path.pop().unwrap_or(0);
                    u = self.to[self.rev[a]];
                    next_arc[u] += 1;
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::util::Rng;

    /// The cheapest cut by trying every labelling of the nodes.
    fn brute_force(n: usize, terminals: &[(i64, i64)], edges: &[(usize, usize, i64, i64)]) -> i64 {
        (0..1u32 << n)
            .map(|labels| cut_cost(labels, terminals, edges))
            .min()
            .unwrap_or(0)
    }

    /// The capacity of the cut whose source side is the set bits of `labels`.
    fn cut_cost(labels: u32, terminals: &[(i64, i64)], edges: &[(usize, usize, i64, i64)]) -> i64 {
        let side = |v: usize| labels >> v & 1 == 1;
        let mut cost = 0;
        for (v, &(up, down)) in terminals.iter().enumerate() {
            cost += if side(v) { down } else { up };
        }
        for &(a, b, ab, ba) in edges {
            if side(a) && !side(b) {
                cost += ab;
            }
            if side(b) && !side(a) {
                cost += ba;
            }
        }
        cost
    }

    #[test]
    fn matches_brute_force_on_small_random_graphs() {
        let mut rng = Rng::new(24);
        for case in 0..400 {
            let n = 1 + rng.below(8) as usize;
            let terminals: Vec<(i64, i64)> = (0..n)
                .map(|_| (rng.below(12) as i64, rng.below(12) as i64))
                .collect();
            let edges: Vec<(usize, usize, i64, i64)> = (0..rng.below(3 * n as u64 + 1))
                .map(|_| {
                    (
                        rng.below(n as u64) as usize,
                        rng.below(n as u64) as usize,
                        rng.below(9) as i64,
                        rng.below(9) as i64,
                    )
                })
                .collect();
            let mut graph = MaxFlow::new(n);
            for (v, &(up, down)) in terminals.iter().enumerate() {
                graph.add_terminals(v, up, down);
            }
            for &(a, b, ab, ba) in &edges {
                graph.add_edge(a, b, ab, ba);
            }
            let cut = graph.solve();
            let looped: Vec<_> = edges.iter().copied().filter(|e| e.0 != e.1).collect();
            let best = brute_force(n, &terminals, &looped);
            assert_eq!(cut.flow, best, "case {case}: {terminals:?} {edges:?}");
            // The cut returned has exactly the capacity of the flow.
            let labels = cut
                .source_side
                .iter()
                .enumerate()
                .fold(0u32, |l, (v, &s)| l | (u32::from(s) << v));
            assert_eq!(cut_cost(labels, &terminals, &looped), best, "case {case}");
        }
    }

    #[test]
    fn a_long_chain_is_cut_at_its_weakest_link() {
        // A path far longer than any call stack would take, recursively.
        let n = 200_000;
        let mut graph = MaxFlow::new(n);
        graph.add_terminals(0, 1_000, 0);
        graph.add_terminals(n - 1, 0, 1_000);
        for v in 0..n - 1 {
            let weak = if v == 123_456 { 7 } else { 50 };
            graph.add_edge(v, v + 1, weak, weak);
        }
        let cut = graph.solve();
        assert_eq!(cut.flow, 7);
        assert!(cut.source_side[123_456] && !cut.source_side[123_457]);
        assert_eq!(cut.source_side.iter().filter(|&&s| s).count(), 123_457);
    }
}
