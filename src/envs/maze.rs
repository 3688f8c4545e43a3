//! A gridworld maze whose expert takes a path the learner cannot: the misspecified setting of
//! the GUITAR paper's blocked-path antmaze-umaze experiment (Figure 3), as a tabular problem.
//!
//! ```text
//!   x: 0 1 2 3 4 5 6
//!  y0: S . . D . . G     top corridor; D is a door only the expert can pass
//!  y1: . # # # # # .
//!  y2: . . . . . . .     bottom corridor: the learner's way round
//! ```
//!
//! The agent starts at S and moves up, down, left or right (into a wall it stays);
//! it earns 1 for every step it ends on G, and G is absorbing. The expert's world has the door
//! open and takes the 6-step top route; the learner's world has it closed, so it must learn
//! the 10-step bottom route, which the expert never shows. A *behaviour* policy that is
//! realizable in the learner's world (the bottom route, with a tremble probability of acting at
//! random) produces offline data that covers it.
//!
//! The observation is the one-hot code of the agent's cell, so a linear policy on it is a
//! table; [`Tabular`] gives planners the exact dynamics.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::tabular::{Tabular, World};
use super::{mix_seed, Env, EpisodeReport, StateError, Transition};
use crate::domain::space::{Action, ActionSpace};

pub const WIDTH: usize = 7;
pub const HEIGHT: usize = 3;
pub const CELLS: usize = WIDTH * HEIGHT;
pub const DEFAULT_HORIZON: u32 = 20;
const START: (usize, usize) = (0, 0);
const GOAL: (usize, usize) = (6, 0);
const DOOR: (usize, usize) = (3, 0);

/// Actions: 0 up, 1 down, 2 left, 3 right.
pub const ACTIONS: usize = 4;

pub struct Maze {
    seed: u64,
    horizon: u32,
    world: World,
    cell: usize,
    steps: u32,
    total_return: f64,
}

fn index(x: usize, y: usize) -> usize {
    y * WIDTH + x
}

fn wall(x: usize, y: usize) -> bool {
    y == 1 && (1..=5).contains(&x)
}

impl Maze {
    /// The learner's maze (door closed).
    pub fn new(seed: u64, horizon: Option<u32>) -> Self {
        Maze::in_world(seed, horizon, World::Learner)
    }

    pub fn in_world(seed: u64, horizon: Option<u32>, world: World) -> Self {
        Maze {
            seed,
            horizon: horizon.unwrap_or(DEFAULT_HORIZON).max(1),
            world,
            cell: index(START.0, START.1),
            steps: 0,
            total_return: 0.0,
        }
    }

    fn blocked(&self, x: usize, y: usize) -> bool {
        wall(x, y) || (self.world == World::Learner && (x, y) == DOOR)
    }

    /// The open, random-start maze of the finite-expert-data setting.
    pub fn open(seed: u64, horizon: Option<u32>) -> Self {
        Maze::in_world(seed, horizon, World::Open)
    }

    /// The cell's moves towards the goal along a shortest path in `world` (ties: the lowest
    /// action number), by breadth-first distances.
    fn shortest_action(&self, s: usize) -> usize {
        let distance = self.distances();
        (0..ACTIONS)
            .min_by_key(|&a| {
                let n = self.next(s, a);
                if n == s {
                    usize::MAX
                } else {
                    distance[n]
                }
            })
            .unwrap_or(0)
    }

    /// Breadth-first distance of every cell to the goal in this world.
    fn distances(&self) -> Vec<usize> {
        let mut distance = vec![usize::MAX; CELLS];
        let goal = index(GOAL.0, GOAL.1);
        distance[goal] = 0;
        let mut frontier = vec![goal];
        while !frontier.is_empty() {
            let mut next = Vec::new();
            for s in frontier {
                for n in self.neighbours(s) {
                    if distance[n] == usize::MAX {
                        distance[n] = distance[s] + 1;
                        next.push(n);
                    }
                }
            }
            frontier = next;
        }
        distance
    }

    /// Cells one move away (moves are reversible, so these are also the cells that reach s).
    fn neighbours(&self, s: usize) -> Vec<usize> {
        (0..ACTIONS)
            .map(|a| self.moved(s, a))
            .filter(|&n| n != s)
            .collect()
    }

    /// Where action `a` takes the agent from `s`, ignoring that the goal is absorbing.
    fn moved(&self, s: usize, a: usize) -> usize {
        let (x, y) = (s % WIDTH, s / WIDTH);
        let (nx, ny) = match a {
            0 if y > 0 => (x, y - 1),
            1 if y + 1 < HEIGHT => (x, y + 1),
            2 if x > 0 => (x - 1, y),
            3 if x + 1 < WIDTH => (x + 1, y),
            _ => return s,
        };
        if self.blocked(nx, ny) {
            s
        } else {
            index(nx, ny)
        }
    }

    /// The behaviour policy of the offline data: the shortest path of the learner's world,
    /// with probability `tremble` a uniformly random action instead.
    pub fn behaviour_action(&self, tremble: f64, rng: &mut impl Rng) -> usize {
        if rng.random::<f64>() < tremble {
            return rng.random_range(0..ACTIONS);
        }
        let learner = Maze::in_world(self.seed, Some(self.horizon), World::Learner);
        learner.shortest_action(self.cell)
    }

    pub fn cell(&self) -> usize {
        self.cell
    }
}

impl Tabular for Maze {
    fn states(&self) -> usize {
        CELLS
    }

    fn actions(&self) -> usize {
        ACTIONS
    }

    fn next(&self, s: usize, a: usize) -> usize {
        if s == index(GOAL.0, GOAL.1) {
            return s;
        }
        self.moved(s, a)
    }

    fn reward(&self, s: usize) -> f64 {
        f64::from(u8::from(s == index(GOAL.0, GOAL.1)))
    }

    fn state_of(&self, observation: &[f32]) -> Option<usize> {
        super::one_hot_index(observation, CELLS)
    }

    fn observation_of(&self, s: usize) -> Vec<f32> {
        super::one_hot(s, CELLS)
    }

    fn start(&self) -> usize {
        index(START.0, START.1)
    }
}

impl Env for Maze {
    fn name(&self) -> &'static str {
        match self.world {
            World::Learner => "maze",
            World::Open => "maze-open",
            World::Expert => "maze-expert",
        }
    }

    fn observation_dim(&self) -> usize {
        CELLS
    }

    fn action_space(&self) -> ActionSpace {
        ActionSpace::Discrete { n: ACTIONS as u32 }
    }

    fn horizon(&self) -> u32 {
        self.horizon
    }

    /// Episodes start at S, or in the open maze at a free cell other than G drawn from the
    /// episode seed.
    fn reset(&mut self, episode_seed: u64) -> Vec<f32> {
        self.cell = if self.world == World::Open {
            let mut rng = ChaCha8Rng::seed_from_u64(mix_seed(self.seed, episode_seed));
            let free: Vec<usize> = (0..CELLS)
                .filter(|&s| !wall(s % WIDTH, s / WIDTH) && s != index(GOAL.0, GOAL.1))
                .collect();
            free[rng.random_range(0..free.len())]
        } else {
            self.start()
        };
        self.steps = 0;
        self.total_return = 0.0;
        self.observation_of(self.cell)
    }

    fn step(&mut self, action: &Action) -> Transition {
        let a = match action {
            Action::Discrete(a) => (*a as usize).min(ACTIONS - 1),
            Action::Continuous(_) | Action::MultiDiscrete(_) => 0,
        };
        self.cell = self.next(self.cell, a);
        let reward = self.reward(self.cell);
        self.steps += 1;
        self.total_return += reward;
        Transition {
            observation: self.observation_of(self.cell),
            reward: reward as f32,
            done: self.steps >= self.horizon,
        }
    }

    /// The expert's shortest path in its own world, through the door.
    fn expert_action(&self) -> Action {
        let world = match self.world {
            World::Open => World::Open,
            _ => World::Expert,
        };
        let expert = Maze::in_world(self.seed, Some(self.horizon), world);
        Action::Discrete(expert.shortest_action(self.cell) as u32)
    }

    fn expert_would_intervene(&self) -> bool {
        false
    }

    fn simulator_state(&self) -> Vec<f32> {
        vec![self.cell as f32]
    }

    fn restore(&mut self, state: &[f32]) -> Result<(), StateError> {
        self.cell = super::index_state(state, CELLS, "maze")?;
        Ok(())
    }

    fn report(&self) -> EpisodeReport {
        EpisodeReport {
            steps: self.steps,
            total_return: self.total_return,
            falls: 0,
            laps: 0.0,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn walk(maze: &mut Maze, policy: impl Fn(&Maze) -> Action) -> f64 {
        maze.reset(0);
        for _ in 0..maze.horizon() {
            let a = policy(maze);
            maze.step(&a);
        }
        maze.report().total_return
    }

    #[test]
    fn the_expert_takes_the_door_and_the_learner_cannot() {
        let mut expert_world = Maze::in_world(0, None, World::Expert);
        // G after 6 moves: paid on moves 6 to 20.
        assert_eq!(walk(&mut expert_world, |m| m.expert_action()), 15.0);
        // The expert's actions in the learner's world run into the closed door.
        let mut learner_world = Maze::new(0, None);
        assert_eq!(walk(&mut learner_world, |m| m.expert_action()), 0.0);
        // The behaviour policy goes round: G after 10 moves, paid on moves 10 to 20.
        let behaviour = |m: &Maze| {
            let mut rng = ChaCha8Rng::seed_from_u64(u64::from(m.steps));
            Action::Discrete(m.behaviour_action(0.0, &mut rng) as u32)
        };
        assert_eq!(walk(&mut learner_world, behaviour), 11.0);
    }

    #[test]
    fn walls_doors_and_the_absorbing_goal() {
        let learner = Maze::new(0, None);
        let expert = Maze::in_world(0, None, World::Expert);
        let left_of_door = index(2, 0);
        assert_eq!(learner.next(left_of_door, 3), left_of_door, "door closed");
        assert_eq!(expert.next(left_of_door, 3), index(3, 0), "door open");
        assert_eq!(learner.next(index(1, 0), 1), index(1, 0), "wall below");
        let goal = index(6, 0);
        assert!((0..ACTIONS).all(|a| learner.next(goal, a) == goal));
        assert_eq!(learner.state_of(&learner.observation_of(5)), Some(5));
        assert_eq!(learner.state_of(&[0.0; CELLS]), None);
        let mut m = Maze::new(0, None);
        assert!(m.restore(&[4.0]).is_ok() && m.cell() == 4);
        assert!(m.restore(&[99.0]).is_err() && m.restore(&[1.5]).is_err());
    }
}
