//! The road network of one scene: arms meeting at a junction, with lanes, connectors across
//! the junction, markings, edges, crosswalks, speed bumps, stop signs and a signal plan.

use std::f64::consts::{FRAC_PI_2, PI};

use crate::geometry::{Path, Vec2, add, arc, bezier, dir, scale, wrap};
use scenemotion_rng::Rng;

pub const LANE_WIDTH: f64 = 3.6;
const BIKE_WIDTH: f64 = 1.8;
/// Distance along an arm from the junction box to the stop line; crosswalks lie in between.
pub const STOP_S: f64 = 5.5;
const CROSSWALK_S: (f64, f64) = (1.0, 4.5);

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Layout {
    SignalisedCross,
    AllWayStopCross,
    SignalisedTee,
    TwoWayStopTee,
    Through,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Control {
    /// Traffic signal of the given phase group.
    Signal(usize),
    /// A stop sign; `all_way` tells whether every approach has one.
    Stop {
        all_way: bool,
    },
    None,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Turn {
    Straight,
    Left,
    Right,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum LaneRole {
    Incoming { arm: usize },
    Outgoing { arm: usize },
    Connector { from: usize, to: usize, turn: Turn },
}

#[derive(Clone, Debug)]
pub struct Lane {
    pub id: i64,
    pub role: LaneRole,
    pub bike: bool,
    pub path: Path,
    pub speed_limit: f64,
    pub entry: Vec<usize>,
    pub exit: Vec<usize>,
}

#[derive(Clone, Debug)]
pub struct Arm {
    pub angle: f64,
    pub spine: Path,
    pub control: Control,
    pub incoming: Vec<usize>,
    pub outgoing: Vec<usize>,
    pub bike_in: Option<usize>,
    pub bike_out: Option<usize>,
    /// Half widths of the carriageway to the left (incoming side) and right of the spine.
    pub half_left: f64,
    pub half_right: f64,
    pub crosswalk: Option<[Vec2; 4]>,
    pub speed_bump: Option<[Vec2; 4]>,
    pub minor: bool,
}

impl Arm {
    /// A point at arc length `s` along the spine, `d` metres to its left.
    pub fn point(&self, s: f64, d: f64) -> Vec2 {
        let p = self.spine.at(s);
        let h = self.spine.heading(s);
        add(p, scale(dir(h + FRAC_PI_2), d))
    }
}

/// Fixed-time signal plan: phase groups in turn, each green, then yellow, then all red.
#[derive(Clone, Debug)]
pub struct SignalPlan {
    pub green: Vec<f64>,
    pub yellow: f64,
    pub all_red: f64,
    pub offset: f64,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Light {
    Go,
    Caution,
    Stop,
}

impl SignalPlan {
    fn cycle(&self) -> f64 {
        self.green.iter().map(|g| g + self.yellow + self.all_red).sum()
    }

    pub fn light(&self, group: usize, t: f64) -> Light {
        let mut x = (t + self.offset).rem_euclid(self.cycle());
        for (g, green) in self.green.iter().enumerate() {
            let span = green + self.yellow + self.all_red;
            if x < span {
                return if g != group {
                    Light::Stop
                } else if x < *green {
                    Light::Go
                } else if x < green + self.yellow {
                    Light::Caution
                } else {
                    Light::Stop
                };
            }
            x -= span;
        }
        Light::Stop
    }
}

pub struct World {
    pub layout: Layout,
    pub arms: Vec<Arm>,
    pub lanes: Vec<Lane>,
    pub signal: Option<SignalPlan>,
    /// Centre-line markings and lane separators: (line type wire value, polyline).
    pub lines: Vec<(i64, Path)>,
    pub edges: Vec<Path>,
    pub speed_limit: f64,
}

impl World {
    pub fn generate(rng: &mut Rng) -> World {
        let layout = match rng.weighted(&[0.35, 0.2, 0.15, 0.15, 0.15]) {
            0 => Layout::SignalisedCross,
            1 => Layout::AllWayStopCross,
            2 => Layout::SignalisedTee,
            3 => Layout::TwoWayStopTee,
            _ => Layout::Through,
        };
        let base = rng.range(-PI, PI);
        let jitter = |rng: &mut Rng| rng.range(-0.2, 0.2);
        let angles: Vec<f64> = match layout {
            Layout::SignalisedCross | Layout::AllWayStopCross => {
                (0..4).map(|k| base + k as f64 * FRAC_PI_2 + jitter(rng)).collect()
            }
            Layout::SignalisedTee | Layout::TwoWayStopTee => {
                vec![base, base + PI + jitter(rng) * 0.5, base + FRAC_PI_2 + jitter(rng)]
            }
            Layout::Through => vec![base, base + PI + jitter(rng) * 0.3],
        };
        let speed_limit = [11.2, 13.4, 15.6, 17.9][rng.int(0, 3)];
        let box_radius = if layout == Layout::Through { 4.0 } else { rng.range(6.0, 9.0) };
        let signalised = matches!(layout, Layout::SignalisedCross | Layout::SignalisedTee);
        let lanes_per_direction = if layout == Layout::Through || rng.chance(0.5) { rng.int(1, 2) } else { 1 };
        let bikes = rng.chance(0.4);

        let mut arms = Vec::new();
        for (i, &angle) in angles.iter().enumerate() {
            let minor = matches!(layout, Layout::SignalisedTee | Layout::TwoWayStopTee) && i == 2;
            let lanes = if minor { 1 } else { lanes_per_direction };
            let kappa = if rng.chance(0.45) { rng.range(-1.0, 1.0) / rng.range(90.0, 250.0) } else { 0.0 };
            let length = rng.range(70.0, 110.0);
            let start = scale(dir(angle), box_radius);
            let control = match layout {
                Layout::SignalisedCross => Control::Signal(i % 2),
                Layout::SignalisedTee => Control::Signal(usize::from(minor)),
                Layout::AllWayStopCross => Control::Stop { all_way: true },
                Layout::TwoWayStopTee if minor => Control::Stop { all_way: false },
                _ => Control::None,
            };
            let bike = bikes && !minor;
            let half = lanes as f64 * LANE_WIDTH + if bike { BIKE_WIDTH } else { 0.0 };
            arms.push(Arm {
                angle,
                spine: arc(start, angle, kappa, length),
                control,
                incoming: Vec::new(),
                outgoing: Vec::new(),
                bike_in: None,
                bike_out: None,
                half_left: half,
                half_right: half,
                crosswalk: None,
                speed_bump: None,
                minor,
            });
        }

        let mut world = World {
            layout,
            arms,
            lanes: Vec::new(),
            signal: signalised.then(|| SignalPlan {
                green: (0..2).map(|_| rng.range(9.0, 16.0)).collect(),
                yellow: 3.0,
                all_red: 1.5,
                offset: rng.range(0.0, 40.0),
            }),
            lines: Vec::new(),
            edges: Vec::new(),
            speed_limit,
        };
        world.build_lanes(rng, lanes_per_direction, bikes);
        world.build_connectors();
        world.build_markings(rng);
        world
    }

    fn add_lane(&mut self, lane: Lane) -> usize {
        self.lanes.push(lane);
        self.lanes.len() - 1
    }

    fn build_lanes(&mut self, rng: &mut Rng, lanes_per_direction: usize, bikes: bool) {
        let mut next_id = rng.int(100, 900) as i64;
        let mut id = || {
            next_id += 1;
            next_id
        };
        for a in 0..self.arms.len() {
            let arm = self.arms[a].clone();
            let lanes = if arm.minor { 1 } else { lanes_per_direction };
            let end = arm.spine.length();
            let outward = arm.spine.slice(STOP_S, end);
            for k in 0..lanes {
                let d = LANE_WIDTH * (k as f64 + 0.5);
                let incoming = self.add_lane(Lane {
                    id: id(),
                    role: LaneRole::Incoming { arm: a },
                    bike: false,
                    path: outward.offset(d).reversed(),
                    speed_limit: self.speed_limit,
                    entry: Vec::new(),
                    exit: Vec::new(),
                });
                let outgoing = self.add_lane(Lane {
                    id: id(),
                    role: LaneRole::Outgoing { arm: a },
                    bike: false,
                    path: outward.offset(-d),
                    speed_limit: self.speed_limit,
                    entry: Vec::new(),
                    exit: Vec::new(),
                });
                self.arms[a].incoming.push(incoming);
                self.arms[a].outgoing.push(outgoing);
            }
            if bikes && !arm.minor {
                let d = lanes as f64 * LANE_WIDTH + BIKE_WIDTH / 2.0;
                let bike_lane = |role, path| Lane {
                    id: 0,
                    role,
                    bike: true,
                    path,
                    speed_limit: 8.0,
                    entry: Vec::new(),
                    exit: Vec::new(),
                };
                let incoming = self.add_lane(Lane {
                    id: id(),
                    ..bike_lane(LaneRole::Incoming { arm: a }, outward.offset(d).reversed())
                });
                let outgoing =
                    self.add_lane(Lane { id: id(), ..bike_lane(LaneRole::Outgoing { arm: a }, outward.offset(-d)) });
                self.arms[a].bike_in = Some(incoming);
                self.arms[a].bike_out = Some(outgoing);
            }
        }
    }

    pub fn turn_between(&self, from: usize, to: usize) -> Option<Turn> {
        if from == to {
            return None;
        }
        let turn = wrap(self.arms[to].angle - (self.arms[from].angle + PI));
        Some(if turn.abs() < 0.8 {
            Turn::Straight
        } else if turn > 0.0 {
            Turn::Left
        } else {
            Turn::Right
        })
    }

    fn connect(&mut self, from_lane: usize, to_lane: usize, from: usize, to: usize, turn: Turn) {
        let (a, b) = (&self.lanes[from_lane].path, &self.lanes[to_lane].path);
        let p0 = *a.points.last().expect("lane points");
        let h0 = a.heading(a.length());
        let p3 = b.points[0];
        let h3 = b.heading(0.0);
        let path = bezier(p0, h0, p3, h3);
        let bike = self.lanes[from_lane].bike;
        let id = self.lanes.iter().map(|l| l.id).max().expect("lanes exist") + 1;
        let speed_limit = if turn == Turn::Straight { self.lanes[from_lane].speed_limit } else { 6.7 };
        let connector = self.add_lane(Lane {
            id,
            role: LaneRole::Connector { from, to, turn },
            bike,
            path,
            speed_limit,
            entry: vec![from_lane],
            exit: vec![to_lane],
        });
        self.lanes[from_lane].exit.push(connector);
        self.lanes[to_lane].entry.push(connector);
    }

    fn build_connectors(&mut self) {
        for from in 0..self.arms.len() {
            for to in 0..self.arms.len() {
                let Some(turn) = self.turn_between(from, to) else { continue };
                let (ins, outs) = (self.arms[from].incoming.clone(), self.arms[to].outgoing.clone());
                match turn {
                    Turn::Straight => {
                        for (k, &lane) in ins.iter().enumerate() {
                            self.connect(lane, outs[k.min(outs.len() - 1)], from, to, turn);
                        }
                    }
                    Turn::Left => self.connect(ins[0], outs[0], from, to, turn),
                    Turn::Right => {
                        self.connect(*ins.last().expect("a lane"), *outs.last().expect("a lane"), from, to, turn)
                    }
                }
                if turn != Turn::Left
                    && let (Some(bike_in), Some(bike_out)) = (self.arms[from].bike_in, self.arms[to].bike_out)
                {
                    self.connect(bike_in, bike_out, from, to, turn);
                }
            }
        }
    }

    fn build_markings(&mut self, rng: &mut Rng) {
        const BROKEN_WHITE: i64 = 1;
        const SOLID_WHITE: i64 = 2;
        const BROKEN_YELLOW: i64 = 4;
        const SOLID_DOUBLE_YELLOW: i64 = 7;
        let arm_count = self.arms.len();
        for a in 0..arm_count {
            let arm = &self.arms[a];
            let end = arm.spine.length();
            let outward = arm.spine.slice(STOP_S, end);
            let centre = if arm.minor || self.layout == Layout::Through && rng.chance(0.3) {
                BROKEN_YELLOW
            } else {
                SOLID_DOUBLE_YELLOW
            };
            let lanes = arm.incoming.len();
            let mut lines = vec![(centre, outward.clone())];
            for k in 1..lanes {
                let d = LANE_WIDTH * k as f64;
                lines.push((BROKEN_WHITE, outward.offset(d)));
                lines.push((BROKEN_WHITE, outward.offset(-d)));
            }
            if arm.bike_in.is_some() {
                let d = LANE_WIDTH * lanes as f64;
                lines.push((SOLID_WHITE, outward.offset(d)));
                lines.push((SOLID_WHITE, outward.offset(-d)));
            }
            let edge_start = 0.0;
            let spine = arm.spine.slice(edge_start, end);
            self.edges.push(spine.offset(arm.half_left));
            self.edges.push(spine.offset(-arm.half_right));
            self.lines.extend(lines);
        }
        // Kerbs around the corners between neighbouring arms (counter-clockwise order).
        let mut order: Vec<usize> = (0..arm_count).collect();
        order.sort_by(|&a, &b| {
            self.arms[a].angle.rem_euclid(2.0 * PI).total_cmp(&self.arms[b].angle.rem_euclid(2.0 * PI))
        });
        if self.layout != Layout::Through {
            for k in 0..arm_count {
                let (a, b) = (order[k], order[(k + 1) % arm_count]);
                let (arm_a, arm_b) = (&self.arms[a], &self.arms[b]);
                let p0 = arm_a.point(0.0, arm_a.half_left);
                let p3 = arm_b.point(0.0, -arm_b.half_right);
                let gap = wrap(arm_b.angle - arm_a.angle).rem_euclid(2.0 * PI);
                let kerb = if gap > 2.6 { Path::new(&[p0, p3]) } else { bezier(p0, arm_a.angle + PI, p3, arm_b.angle) };
                self.edges.push(kerb);
            }
        } else {
            let (a, b) = (&self.arms[0], &self.arms[1]);
            self.edges.push(Path::new(&[a.point(0.0, a.half_left), b.point(0.0, -b.half_right)]));
            self.edges.push(Path::new(&[a.point(0.0, -a.half_right), b.point(0.0, b.half_left)]));
        }
        for a in 0..arm_count {
            let arm = &self.arms[a];
            let wants_crosswalk = match self.layout {
                Layout::Through => a == 0 && rng.chance(0.6),
                _ => rng.chance(0.75),
            };
            if wants_crosswalk {
                let (s0, s1) = CROSSWALK_S;
                let crosswalk = [
                    arm.point(s0, arm.half_left),
                    arm.point(s1, arm.half_left),
                    arm.point(s1, -arm.half_right),
                    arm.point(s0, -arm.half_right),
                ];
                self.arms[a].crosswalk = Some(crosswalk);
            }
            let arm = &self.arms[a];
            if !matches!(arm.control, Control::Signal(_)) && rng.chance(0.25) {
                let s = rng.range(25.0, 45.0);
                self.arms[a].speed_bump = Some([
                    arm.point(s, arm.half_left),
                    arm.point(s + 1.5, arm.half_left),
                    arm.point(s + 1.5, 0.0),
                    arm.point(s, 0.0),
                ]);
            }
        }
    }

    /// The incoming lanes of an arm, bike lane included.
    pub fn incoming_lanes(&self, arm: usize) -> impl Iterator<Item = usize> + '_ {
        self.arms[arm].incoming.iter().copied().chain(self.arms[arm].bike_in)
    }

    /// The crosswalk of an arm as a walking line from its left kerb to its right kerb.
    pub fn crosswalk_line(&self, arm: usize) -> Option<(Vec2, Vec2)> {
        let c = self.arms[arm].crosswalk?;
        let mid = |p: Vec2, q: Vec2| scale(add(p, q), 0.5);
        Some((mid(c[0], c[1]), mid(c[3], c[2])))
    }

    /// Signal state for traffic entering from `arm` at time `t`.
    pub fn light(&self, arm: usize, t: f64) -> Option<Light> {
        match (self.arms[arm].control, &self.signal) {
            (Control::Signal(group), Some(plan)) => Some(plan.light(group, t)),
            _ => None,
        }
    }

    pub fn sidewalk_offset(&self, arm: usize, left: bool) -> f64 {
        let a = &self.arms[arm];
        if left { a.half_left + 1.8 } else { -(a.half_right + 1.8) }
    }
}
