//! Traffic on the road network: vehicles and cyclists follow lanes with the intelligent
//! driver model, slow for curves and speed bumps, stop at red lights and stop signs, yield to
//! oncoming traffic, to whoever holds the junction and to pedestrians in their path;
//! pedestrians walk the sidewalks and cross at crosswalks when they may.

use std::f64::consts::PI;

use crate::geometry::{Path, Vec2, add, dir, dist, scale};
use crate::world::{Control, LaneRole, Light, Turn, World};
use scenemotion_rng::Rng;

pub const DT: f64 = 0.1;
/// Simulated seconds before the first recorded step, so queues and phases have settled.
pub const WARMUP_STEPS: usize = 80;
pub const RECORDED_STEPS: usize = 91;
pub const CURRENT_STEP: usize = 10;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Kind {
    Vehicle,
    Cyclist,
    Pedestrian,
    Parked,
}

/// Intelligent-driver-model parameters of one driver.
#[derive(Clone, Copy, Debug)]
struct Driver {
    max_accel: f64,
    comfort_decel: f64,
    headway: f64,
    min_gap: f64,
}

#[derive(Clone, Copy, Debug)]
struct Crossing {
    /// Arm whose crosswalk this walk crosses, and where on the path the crossing starts.
    arm: usize,
    start: f64,
}

#[derive(Clone, Copy, Debug)]
pub struct Sample {
    pub position: Vec2,
    pub heading: f64,
    pub speed: f64,
}

pub struct Agent {
    pub kind: Kind,
    /// Length, width, height.
    pub size: [f64; 3],
    path: Path,
    /// (lane, start s, end s) of each lane of the route along `path`.
    lanes: Vec<(usize, f64, f64)>,
    /// Places to slow down: (s along the path, speed there).
    slow_points: Vec<(f64, f64)>,
    s: f64,
    v: f64,
    v_desired: f64,
    driver: Driver,
    crossing: Option<Crossing>,
    /// Sideways offset from the path (pedestrians walk a little off the line).
    lateral: f64,
    active: bool,
    stopped_for: f64,
    served_at: Option<f64>,
    last_blocker: Option<usize>,
    /// One entry per recorded step, `None` where the agent is not in the scene.
    pub samples: Vec<Option<Sample>>,
}

impl Agent {
    fn position(&self) -> Vec2 {
        let p = self.path.at(self.s);
        if self.lateral == 0.0 {
            return p;
        }
        add(p, scale(dir(self.path.heading(self.s) + PI / 2.0), self.lateral))
    }

    fn lane_at(&self, s: f64) -> Option<usize> {
        self.lanes.iter().position(|&(_, a, b)| s >= a && s < b)
    }

    fn moves_on_lanes(&self) -> bool {
        matches!(self.kind, Kind::Vehicle | Kind::Cyclist)
    }
}

/// What the simulation produced: every agent's samples and who yielded to whom after the
/// current step.
pub struct Traffic {
    pub agents: Vec<Agent>,
    /// (yielding agent, agent yielded to, number of recorded future steps).
    pub interactions: Vec<(usize, usize, usize)>,
}

struct Snapshot {
    position: Vec2,
    heading: f64,
    speed: f64,
    half_length: f64,
    half_width: f64,
    active: bool,
    kind: Kind,
}

pub fn simulate(world: &World, rng: &mut Rng) -> Traffic {
    let mut sim = Sim { world, agents: Vec::new(), recorded: 0, interactions: Vec::new() };
    let density = rng.range(0.4, 1.0);
    sim.populate(rng, density);
    let arrival_rate = 0.12 * density;
    for step in 0..WARMUP_STEPS + RECORDED_STEPS {
        let t = step as f64 * DT;
        sim.spawn_arrivals(rng, arrival_rate);
        sim.step(t, step.checked_sub(WARMUP_STEPS));
    }
    let mut interactions: Vec<(usize, usize, usize)> = Vec::new();
    for (a, b) in sim.interactions {
        match interactions.iter_mut().find(|(x, y, _)| (*x, *y) == (a, b)) {
            Some(entry) => entry.2 += 1,
            None => interactions.push((a, b, 1)),
        }
    }
    Traffic { agents: sim.agents, interactions }
}

/// A path to follow and, for lane users, the lanes it is made of.
struct Route {
    path: Path,
    lanes: Vec<(usize, f64, f64)>,
}

impl Route {
    /// A path that uses no lane: a walkway, or a parked car's spot.
    fn walk(path: Path) -> Self {
        Route { path, lanes: Vec::new() }
    }
}

struct Sim<'w> {
    world: &'w World,
    agents: Vec<Agent>,
    /// Recorded steps so far: an agent that appears later has no samples before it appears.
    recorded: usize,
    interactions: Vec<(usize, usize)>,
}

fn vehicle_size(rng: &mut Rng) -> [f64; 3] {
    if rng.chance(0.08) {
        [rng.range(7.0, 12.0), rng.range(2.4, 2.6), rng.range(2.9, 3.5)]
    } else {
        [rng.range(4.0, 5.4), rng.range(1.75, 2.1), rng.range(1.4, 1.95)]
    }
}

impl<'w> Sim<'w> {
    fn new_agent(&self, kind: Kind, size: [f64; 3], route: Route, s: f64, v_desired: f64, rng: &mut Rng) -> Agent {
        let Route { path, lanes } = route;
        let slow_points = self.slow_points(&path);
        Agent {
            kind,
            size,
            path,
            lanes,
            slow_points,
            s,
            v: 0.0,
            v_desired,
            driver: Driver {
                max_accel: rng.range(1.2, 2.5),
                comfort_decel: rng.range(1.8, 3.0),
                headway: rng.range(0.9, 1.8),
                min_gap: rng.range(1.5, 3.0),
            },
            crossing: None,
            lateral: 0.0,
            active: true,
            stopped_for: 0.0,
            served_at: None,
            last_blocker: None,
            samples: vec![None; self.recorded],
        }
    }

    fn slow_points(&self, path: &Path) -> Vec<(f64, f64)> {
        let mut out = Vec::new();
        for arm in &self.world.arms {
            let Some(bump) = arm.speed_bump else { continue };
            let centre = scale(add(add(bump[0], bump[1]), add(bump[2], bump[3])), 0.25);
            if let Some(i) = path.points.iter().position(|p| dist(*p, centre) < 2.5) {
                out.push((path.s[i], 3.0));
            }
        }
        out
    }

    /// A route from an incoming lane through the junction: lanes and their joined path.
    fn route_from(&self, lane: usize, rng: &mut Rng) -> Route {
        let exits = &self.world.lanes[lane].exit;
        let mut lanes = vec![lane];
        if !exits.is_empty() {
            let weights: Vec<f64> = exits
                .iter()
                .map(|&c| match self.world.lanes[c].role {
                    LaneRole::Connector { turn: Turn::Straight, .. } => 0.55,
                    LaneRole::Connector { turn: Turn::Left, .. } => 0.25,
                    _ => 0.2,
                })
                .collect();
            let connector = exits[rng.weighted(&weights)];
            lanes.push(connector);
            lanes.extend(self.world.lanes[connector].exit.first().copied());
        }
        self.join(&lanes)
    }

    fn join(&self, lanes: &[usize]) -> Route {
        let parts: Vec<&Path> = lanes.iter().map(|&l| &self.world.lanes[l].path).collect();
        let path = Path::concat(&parts);
        let mut spans = Vec::new();
        let mut start = 0.0;
        for &l in lanes {
            let len = self.world.lanes[l].path.length();
            spans.push((l, start, start + len));
            start += len;
        }
        Route { path, lanes: spans }
    }

    fn add_vehicle_on(&mut self, lane: usize, s: f64, kind: Kind, rng: &mut Rng) {
        let incoming = matches!(self.world.lanes[lane].role, LaneRole::Incoming { .. });
        let route = if incoming { self.route_from(lane, rng) } else { self.join(&[lane]) };
        let (size, v_desired) = match kind {
            Kind::Cyclist => ([rng.range(1.6, 1.9), rng.range(0.6, 0.8), rng.range(1.6, 1.8)], rng.range(3.5, 7.0)),
            _ => (vehicle_size(rng), self.world.lanes[lane].speed_limit * rng.range(0.8, 1.15)),
        };
        let mut agent = self.new_agent(kind, size, route, s, v_desired, rng);
        agent.v = v_desired * rng.range(0.4, 1.0);
        self.agents.push(agent);
    }

    fn populate(&mut self, rng: &mut Rng, density: f64) {
        let world = self.world;
        for (lane_index, lane) in world.lanes.iter().enumerate() {
            let (is_incoming, share) = match lane.role {
                LaneRole::Incoming { .. } => (true, 1.0),
                LaneRole::Outgoing { .. } => (false, 0.5),
                LaneRole::Connector { .. } => continue,
            };
            let kind = if lane.bike { Kind::Cyclist } else { Kind::Vehicle };
            let mean_gap = if lane.bike { 60.0 } else { 14.0 + 30.0 * (1.0 - density) } / share;
            let len = lane.path.length();
            let mut s = if is_incoming { len - rng.range(3.0, 10.0) } else { rng.range(5.0, 20.0) };
            while s > 3.0 && s < len - 3.0 {
                if rng.chance(0.85 * share.min(1.0)) || lane.bike {
                    self.add_vehicle_on(lane_index, s, kind, rng);
                }
                let gap = 7.5 + -mean_gap * rng.unit().max(1e-9).ln();
                s += if is_incoming { -gap } else { gap };
            }
        }
        // Cyclists share the kerb lane where there is no bike lane.
        if !world.lanes.iter().any(|l| l.bike) && rng.chance(0.35) {
            let arm = rng.int(0, world.arms.len() - 1);
            let lane = *world.arms[arm].incoming.last().expect("arms have lanes");
            let s = rng.range(10.0, world.lanes[lane].path.length() - 10.0);
            self.add_vehicle_on(lane, s, Kind::Cyclist, rng);
        }
        self.add_parked(rng);
        self.add_pedestrians(rng, density);
    }

    fn add_parked(&mut self, rng: &mut Rng) {
        for _ in 0..rng.int(0, 3) {
            let arm = rng.int(0, self.world.arms.len() - 1);
            let a = &self.world.arms[arm];
            let s = rng.range(20.0, a.spine.length() - 5.0);
            let left = rng.chance(0.5);
            let d = if left { a.half_left + 1.3 } else { -(a.half_right + 1.3) };
            let heading = a.spine.heading(s) + if left { PI } else { 0.0 };
            let p = a.point(s, d);
            let path = Path::new(&[p, add(p, dir(heading))]);
            let agent = self.new_agent(Kind::Parked, vehicle_size(rng), Route::walk(path), 0.0, 0.0, rng);
            self.agents.push(agent);
        }
    }

    fn add_pedestrians(&mut self, rng: &mut Rng, density: f64) {
        let world = self.world;
        let count = rng.int(0, (2.0 + 6.0 * density) as usize);
        for _ in 0..count {
            let arm = rng.int(0, world.arms.len() - 1);
            let a = &world.arms[arm];
            let left = rng.chance(0.5);
            let (near, far) = (world.sidewalk_offset(arm, left), world.sidewalk_offset(arm, !left));
            let size = [rng.range(0.5, 0.9), rng.range(0.5, 0.9), rng.range(1.5, 1.9)];
            let speed = rng.range(1.0, 1.6);
            let start_s = rng.range(7.0, 25.0);
            let mid_s = 2.75;
            let kind = rng.weighted(&[0.55, 0.3, 0.15]);
            let mut agent = if kind == 0 && a.crosswalk.is_some() {
                // Walk to the crosswalk, cross, walk on along the far sidewalk.
                let points = [
                    a.point(start_s, near),
                    a.point(mid_s, near),
                    a.point(mid_s, far),
                    a.point(rng.range(8.0, 30.0), far),
                ];
                let path = Path::new(&points);
                let start = dist(points[0], points[1]);
                let mut agent =
                    self.new_agent(Kind::Pedestrian, size, Route::walk(path), rng.range(0.0, start * 0.8), speed, rng);
                agent.crossing = Some(Crossing { arm, start });
                agent
            } else if kind <= 1 {
                let (s0, s1) = if rng.chance(0.5) { (start_s, start_s + 30.0) } else { (start_s + 30.0, start_s) };
                let path = Path::new(&[a.point(s0, near), a.point(s1, near)]);
                self.new_agent(Kind::Pedestrian, size, Route::walk(path), rng.range(0.0, 5.0), speed, rng)
            } else {
                // Someone standing at the kerb.
                let p = a.point(start_s, near + rng.range(-0.5, 0.5));
                let path = Path::new(&[p, add(p, dir(rng.range(-PI, PI)))]);
                self.new_agent(Kind::Pedestrian, size, Route::walk(path), 0.0, 0.0, rng)
            };
            agent.lateral = rng.range(-0.4, 0.4);
            agent.v = agent.v_desired;
            self.agents.push(agent);
        }
    }

    fn spawn_arrivals(&mut self, rng: &mut Rng, rate: f64) {
        let world = self.world;
        for arm in 0..world.arms.len() {
            for lane in world.incoming_lanes(arm).collect::<Vec<_>>() {
                let bike = world.lanes[lane].bike;
                let lane_rate = if bike { rate * 0.15 } else { rate };
                if !rng.chance(lane_rate * DT) {
                    continue;
                }
                let start = world.lanes[lane].path.points[0];
                if self.agents.iter().any(|a| a.active && dist(a.position(), start) < 15.0) {
                    continue;
                }
                self.add_vehicle_on(lane, 0.0, if bike { Kind::Cyclist } else { Kind::Vehicle }, rng);
            }
        }
    }

    fn snapshot(&self) -> Vec<Snapshot> {
        self.agents
            .iter()
            .map(|a| Snapshot {
                position: a.position(),
                heading: a.path.heading(a.s),
                speed: a.v,
                half_length: a.size[0] / 2.0,
                half_width: a.size[1] / 2.0,
                active: a.active,
                kind: a.kind,
            })
            .collect()
    }

    fn step(&mut self, t: f64, recorded: Option<usize>) {
        let snap = self.snapshot();
        // Decide for everyone from the same snapshot, then move everyone.
        let mut accels = vec![0.0; self.agents.len()];
        let mut blockers = vec![None; self.agents.len()];
        let mut walking = vec![false; self.agents.len()];
        for i in 0..self.agents.len() {
            if !self.agents[i].active {
                continue;
            }
            match self.agents[i].kind {
                Kind::Vehicle | Kind::Cyclist => (accels[i], blockers[i]) = self.drive(i, t, &snap),
                Kind::Pedestrian => walking[i] = self.may_walk(i, t, &snap),
                Kind::Parked => {}
            }
        }
        let world = self.world;
        for (i, agent) in self.agents.iter_mut().enumerate() {
            if !agent.active {
                if recorded.is_some() {
                    agent.samples.push(None);
                }
                continue;
            }
            match agent.kind {
                Kind::Vehicle | Kind::Cyclist => {
                    let v = (agent.v + accels[i] * DT).max(0.0);
                    agent.s += (agent.v + v) / 2.0 * DT;
                    agent.v = v;
                    agent.stopped_for = if v < 0.2 { agent.stopped_for + DT } else { 0.0 };
                    agent.last_blocker = blockers[i];
                    // A full stop close to a stop sign's line earns the right to go when clear.
                    if agent.served_at.is_none()
                        && agent.stopped_for >= 0.8
                        && next_stop_line(world, agent).is_some_and(|(_, gap)| gap < 3.0)
                    {
                        agent.served_at = Some(t);
                    }
                    if agent.s > agent.path.length() - agent.size[0] / 2.0 {
                        agent.active = false;
                    }
                }
                Kind::Pedestrian => {
                    let target = if walking[i] { agent.v_desired } else { 0.0 };
                    agent.v += (target - agent.v).clamp(-0.75, 0.5);
                    agent.s += agent.v * DT;
                    if agent.s > agent.path.length() {
                        agent.active = false;
                    }
                }
                Kind::Parked => {}
            }
            if recorded.is_some() {
                let sample = agent.active.then(|| Sample {
                    position: agent.position(),
                    heading: agent.path.heading(agent.s),
                    speed: agent.v,
                });
                agent.samples.push(sample);
            }
        }
        if recorded.is_some() {
            self.recorded += 1;
        }
        if let Some(step) = recorded
            && step >= CURRENT_STEP
        {
            for (i, blocker) in blockers.iter().enumerate() {
                if let Some(j) = *blocker {
                    self.interactions.push((i, j));
                }
            }
        }
    }

    /// Acceleration of a vehicle or cyclist, and the agent it yields to (if that is what binds).
    fn drive(&self, i: usize, t: f64, snap: &[Snapshot]) -> (f64, Option<usize>) {
        let me = &self.agents[i];
        let d = &me.driver;
        let half = me.size[0] / 2.0;
        let v = me.v;
        // Free-road speed, lowered ahead of curves and speed bumps.
        let mut v0 = me.v_desired.max(0.1);
        let mut ahead = 0.0;
        while ahead <= 50.0 {
            let kappa = me.path.curvature(me.s + ahead);
            if kappa > 2e-3 {
                let v_curve = (2.2 / kappa).sqrt();
                v0 = v0.min((v_curve * v_curve + 2.0 * d.comfort_decel * ahead).sqrt());
            }
            ahead += 2.0;
        }
        for &(s, v_slow) in &me.slow_points {
            let gap = s - me.s;
            if gap > -2.0 {
                v0 = v0.min((v_slow * v_slow + 2.0 * d.comfort_decel * gap.max(0.0)).sqrt());
            }
        }
        let mut obstacles: Vec<(f64, f64, f64, Option<usize>)> = Vec::new(); // gap, speed, min gap, who

        // Anyone standing in the path ahead.
        let lookahead = (v * 3.0 + 10.0).clamp(12.0, 45.0);
        let my_pos = snap[i].position;
        for (j, other) in snap.iter().enumerate() {
            if j == i || !other.active || dist(my_pos, other.position) > lookahead + 8.0 {
                continue;
            }
            let radius = me.size[1] / 2.0 + other.half_width + if other.kind == Kind::Pedestrian { 1.0 } else { 0.35 };
            let mut ahead = half * 0.5;
            while ahead <= lookahead {
                let p = me.path.at(me.s + ahead);
                if dist(p, other.position) < radius {
                    let tangent = me.path.heading(me.s + ahead);
                    let alignment = (other.heading - tangent).cos();
                    let (extent, speed) = if alignment > 0.7 {
                        (other.half_length, other.speed * alignment)
                    } else {
                        (other.half_width, 0.0)
                    };
                    let crossing = alignment <= 0.7;
                    // Two agents crossing each other's path: the lower index goes first.
                    let mutual = crossing && self.agents[j].last_blocker == Some(i) && i < j;
                    if !mutual {
                        obstacles.push((ahead - half - extent, speed, d.min_gap, Some(j)));
                    }
                    break;
                }
                ahead += 1.0;
            }
        }
        if let Some((gap, blocker)) = self.stop_line(i, t, snap) {
            obstacles.push((gap, 0.0, 0.8, blocker));
        }
        let free = 1.0 - (v / v0).powi(4);
        let mut interaction = 0.0f64;
        let mut binding = None;
        for (gap, speed, min_gap, who) in obstacles {
            let desired =
                min_gap + (v * d.headway + v * (v - speed) / (2.0 * (d.max_accel * d.comfort_decel).sqrt())).max(0.0);
            let term = (desired / gap.max(0.1)).powi(2);
            if term > interaction {
                interaction = term;
                binding = who;
            }
        }
        let accel = (d.max_accel * (free - interaction)).clamp(-9.0, d.max_accel);
        let yielding = binding.filter(|_| accel < -0.3 || v < 1.0);
        (accel, yielding)
    }

    /// The stop line this agent must hold at, as (gap from its front, who it waits for).
    fn stop_line(&self, i: usize, t: f64, snap: &[Snapshot]) -> Option<(f64, Option<usize>)> {
        let me = &self.agents[i];
        let (connector, gap) = next_stop_line(self.world, me)?;
        let LaneRole::Connector { from, turn, .. } = self.world.lanes[connector].role else { return None };
        match self.world.arms[from].control {
            Control::Signal(_) => match self.world.light(from, t)? {
                Light::Stop => Some((gap, None)),
                Light::Caution => (gap > me.v * me.v / (2.0 * 3.0) + 1.0).then_some((gap, None)),
                Light::Go if turn == Turn::Left && gap < 25.0 => self.oncoming(from, snap).map(|j| (gap, Some(j))),
                Light::Go => None,
            },
            Control::Stop { all_way } => {
                if me.served_at.is_none() {
                    return Some((gap, None));
                }
                let blocker = self.junction_holder(i, from).or_else(|| {
                    if all_way { self.earlier_at_stop(i, from) } else { self.major_approaching(from, snap) }
                });
                blocker.map(|j| (gap, Some(j)))
            }
            Control::None => None,
        }
    }

    /// Vehicles coming the other way that a left turn from `from` must let pass.
    fn oncoming(&self, from: usize, snap: &[Snapshot]) -> Option<usize> {
        let opposite =
            (0..self.world.arms.len()).find(|&a| self.world.turn_between(from, a) == Some(Turn::Straight))?;
        self.agents.iter().enumerate().position(|(j, a)| {
            if !a.active || !a.moves_on_lanes() {
                return false;
            }
            let Some(k) = a.lane_at(a.s) else { return false };
            match self.world.lanes[a.lanes[k].0].role {
                LaneRole::Incoming { arm } if arm == opposite => {
                    let to_line = a.lanes[k].2 - a.s;
                    let turning_left = a.lanes.get(k + 1).is_some_and(|(c, _, _)| {
                        matches!(self.world.lanes[*c].role, LaneRole::Connector { turn: Turn::Left, .. })
                    });
                    !turning_left && snap[j].speed > 1.0 && to_line < 8.0 + snap[j].speed * 4.0
                }
                LaneRole::Connector { from: f, turn, .. } => f == opposite && turn != Turn::Left,
                _ => false,
            }
        })
    }

    /// Someone from another approach inside the junction.
    fn junction_holder(&self, i: usize, from: usize) -> Option<usize> {
        self.agents.iter().enumerate().position(|(j, a)| {
            j != i
                && a.active
                && a.moves_on_lanes()
                && a.lane_at(a.s).is_some_and(|k| {
                    let (lane, start, end) = a.lanes[k];
                    matches!(self.world.lanes[lane].role, LaneRole::Connector { from: f, .. } if f != from)
                        && a.s < start + 0.8 * (end - start)
                })
        })
    }

    /// At an all-way stop: someone on another approach who stopped first and still waits.
    fn earlier_at_stop(&self, i: usize, from: usize) -> Option<usize> {
        let mine = self.agents[i].served_at.unwrap_or(f64::INFINITY);
        self.agents.iter().enumerate().position(|(j, a)| {
            j != i
                && a.active
                && a.served_at.is_some_and(|s| s < mine)
                && a.lane_at(a.s).is_some_and(
                    |k| matches!(self.world.lanes[a.lanes[k].0].role, LaneRole::Incoming { arm } if arm != from),
                )
        })
    }

    /// At a two-way stop: traffic on the major road close enough to reach the junction soon.
    fn major_approaching(&self, from: usize, snap: &[Snapshot]) -> Option<usize> {
        self.agents.iter().enumerate().position(|(j, a)| {
            a.active
                && a.moves_on_lanes()
                && a.lane_at(a.s).is_some_and(|k| match self.world.lanes[a.lanes[k].0].role {
                    LaneRole::Incoming { arm } if arm != from => {
                        a.lanes[k].2 - a.s < 6.0 + snap[j].speed * 4.5 && snap[j].speed > 1.0
                    }
                    _ => false,
                })
        })
    }

    /// Whether a pedestrian may keep walking: not at a kerb waiting to cross.
    fn may_walk(&self, i: usize, t: f64, snap: &[Snapshot]) -> bool {
        let me = &self.agents[i];
        let Some(c) = me.crossing else { return true };
        if me.s < c.start - 1.0 || me.s > c.start + 0.2 {
            return true;
        }
        if let Some(light) = self.world.light(c.arm, t) {
            // Cross while the traffic of this arm has red, and not in its last seconds.
            if light != Light::Stop || self.world.light(c.arm, t + 4.0) != Some(Light::Stop) {
                return false;
            }
        }
        let (a, b) = self.world.crosswalk_line(c.arm).expect("a crossing has a crosswalk");
        let mid = scale(add(a, b), 0.5);
        !snap.iter().any(|o| {
            o.active
                && matches!(o.kind, Kind::Vehicle | Kind::Cyclist)
                && o.speed > 2.0
                && dist(o.position, mid) < 6.0 + o.speed * 1.5
        })
    }
}

/// The next stop line on an agent's route: the connector behind it and the gap from the
/// agent's front to it. `None` once the front is past the line.
fn next_stop_line(world: &World, agent: &Agent) -> Option<(usize, f64)> {
    let current = agent.lane_at(agent.s)?;
    let (connector, line_s, _) =
        *agent.lanes[current..].iter().find(|(l, _, _)| matches!(world.lanes[*l].role, LaneRole::Connector { .. }))?;
    let gap = line_s - (agent.s + agent.size[0] / 2.0);
    (gap >= -0.5).then_some((connector, gap))
}
