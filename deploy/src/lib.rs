//! `imitate`: every role of the system as a subcommand, plus the launcher's commands.
//!
//! `imitate run` prepares a run directory and re-executes this program once per role
//! (`imitate learner|expert|actor --run DIR`), so each role is a separate OS process that
//! a user can also start by hand; `--in-process` runs the same role loops as threads of
//! one process instead. This crate is only the command line: the loops live in the
//! `actor`, `expert` and `learner` crates, starting and supervising them in `launch`, the
//! benchmarks in `bench`.
//!
//! A library as well as the binary (`src/main.rs` is [`cli`] on the process's
//! arguments), so that a host such as the Python package runs the same command line in
//! its own process ([`cli`], [`run`]); its roles are then started through the host's
//! program ([`imitate_protocol::exe::SelfExe`]).

mod commands;
mod render;

#[cfg(feature = "hosts")]
use imitate_launch::joined_host;
use imitate_launch::say;
pub use imitate_launch::{BridgeArgs, RunArgs};
use imitate_launch::{launcher, roles, sweep};
use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Args, Parser, Subcommand};

/// Imitation learning on rapier physics: behaviour cloning and DAgger with actor,
/// expert-labeller and learner processes talking over iceoryx2 shared memory.
#[derive(Parser)]
#[command(name = "imitate", version, about, long_about = None, after_help = EXAMPLES)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

const EXAMPLES: &str = "Examples:
  imitate run configs/reacher-dagger.toml              # learner + expert + 2 actors
  imitate run configs/reacher-dagger.toml --actors 4
  imitate run configs/reacher-bc.toml --name bc-baseline --out runs
  imitate eval runs/bc-baseline/policy.safetensors --episodes 100
  imitate eval --expert pointmaze-medium                # the oracle's own figures
  imitate eval runs/bc-baseline/policy.safetensors --trace steps.csv
  imitate run configs/pointmaze-fork-diffusion-bc.toml --dataset runs/pointmaze-fork-gaussian-bc
  imitate run configs/reacher-dagger.toml --init-from runs/bc-baseline/policy.safetensors
  imitate resume runs/reacher-dagger                    # after Ctrl-C or a crash
  imitate run configs/reacher-dagger.toml --listen tcp/0.0.0.0:7447 --secret-file key
  imitate secret key                                   # then copy key to every host
  imitate certs tls --host hostA --host hostB          # TLS: tls/hostA:7447, --tls-*
  imitate join tcp/hostA:7447 --actors 8 --secret-file key   # on another host
  imitate run configs/reacher-dagger.toml --in-process  # every role as a thread of one process
  imitate plot runs/reacher-dagger runs/reacher-bc --y success_rate --out compare.png
  imitate sweep configs/reacher-dagger.toml --set train.lr=3e-4,1e-3,3e-3 --seeds 0,1,2 --out sweeps/lr
  imitate render runs/reacher-dagger/policy.safetensors --episodes 3 --out reacher.gif
  imitate render --expert pointmaze-medium --out maze.gif
  imitate bench all --markdown BENCHMARKS.md            # the speed figures
  imitate envs
  imitate envs --gymnasium v5                          # what Gymnasium can make (Python package)
  imitate import minari mujoco/reacher/expert-v0 --out demos   # a Minari dataset (Python package)
  imitate export minari runs/reacher-dagger --name imitate/reacher-dagger-v0
  imitate export lerobot runs/reacher-dagger --out reacher-lerobot

Logs of every role go to <run dir>/logs/<role>.log (level from RUST_LOG, default info).
Policy inference takes the fastest kernel this CPU has (AVX-512, AVX2+FMA, portable);
IMITATE_KERNEL=portable|avx2|avx512 forces one (hosts of one run must take the same).";

/// How `run` and `resume` start the roles.
#[derive(Args)]
pub struct ModeArgs {
    /// Run every role as a thread of this process (iceoryx2 local services) instead of a
    /// process each: the same loops and the same data, one process to debug or profile.
    #[arg(long)]
    pub in_process: bool,
    /// The Python interpreter, with the imitate package installed, that a config needing
    /// Python (a Gymnasium env, a Python expert) is handed to (default: $IMITATE_PYTHON,
    /// then python3 on PATH).
    #[arg(long, value_name = "PYTHON")]
    pub python: Option<PathBuf>,
}

impl ModeArgs {
    /// The mode (and `--python`, made the interpreter a Python config is handed to).
    fn mode(&self) -> launcher::Mode {
        if let Some(p) = &self.python {
            imitate_launch::python_host::use_interpreter(p);
        }
        if self.in_process {
            launcher::Mode::InProcess
        } else {
            launcher::Mode::Processes
        }
    }
}

#[derive(Subcommand)]
enum Command {
    /// Run an experiment: start the learner, the expert and N actors, supervise them, and
    /// leave config.toml, log.csv, curve.png and curve.svg, policy.safetensors,
    /// checkpoints/, dataset/ and tensorboard/ (TensorBoard's event files) in the run
    /// directory.
    Run {
        #[command(flatten)]
        args: RunArgs,
        #[command(flatten)]
        mode: ModeArgs,
        #[command(flatten)]
        bridge: BridgeArgs,
    },
    /// Go on with an interrupted run (killed, crashed, Ctrl-C): starts every role again on
    /// its directory; training resumes after the last round in log.csv from that round's
    /// checkpoint and the dataset on disk (the interrupted round is done again).
    Resume {
        /// The run directory (runs/<name>).
        run: PathBuf,
        /// Number of actor processes from now on (overrides run.actors in its config.toml;
        /// the data do not depend on it).
        #[arg(long)]
        actors: Option<usize>,
        #[command(flatten)]
        mode: ModeArgs,
        #[command(flatten)]
        bridge: BridgeArgs,
    },
    /// Add this host's actors (and labellers) to a run on another host, whose launcher
    /// listens (`imitate run CONFIG --listen ENDPOINT`). The run's config comes from
    /// there; this host's build must compute the same schema from it, and infer with the
    /// same kernels, or the run refuses it (both sides say why). The roles here claim
    /// blocks, receive weights and send rows through a bridge; Ctrl-C (or this host going
    /// away) hands their blocks to the run's other actors. Ends when the run does.
    /// (A build with the cargo feature `hosts`: `cargo build --release --features hosts`.)
    Join(JoinCmd),
    /// Write a fresh shared secret for runs across hosts (256 random bits as hex) to a new
    /// file readable by its owner only; copy it to every host and give it to `run
    /// --listen` and `join` as --secret-file.
    Secret {
        /// The file to create (an existing one is left as it is).
        file: PathBuf,
    },
    /// Make a run's TLS certificates in DIR: a certificate authority (ca.pem; ca.key to
    /// make more later, which stays on this host) and for each --host a certificate and
    /// key (HOST.pem, HOST.key, owner-only). Give every host ca.pem and its own pair
    /// (--tls-ca, --tls-cert, --tls-key); host A's --host is the name or address joining
    /// hosts reach it at (tls/HOST:PORT). Existing files are kept: run it again with new
    /// hosts to add them.
    Certs {
        /// Where the files go.
        dir: PathBuf,
        /// A host name or IP address to make a certificate for (one flag per host).
        #[arg(long = "host", value_name = "NAME", required = true)]
        hosts: Vec<String>,
    },
    /// Role: the bridge of a run to other hosts (started by `run --listen`).
    #[command(hide = true)]
    Bridge {
        #[arg(long)]
        run: PathBuf,
        #[arg(long)]
        listen: String,
        #[arg(long)]
        secret_file: Option<PathBuf>,
        #[command(flatten)]
        tls: imitate_launch::TlsArgs,
    },
    /// Change the number of actors of a live run: its launcher starts new actors, or asks
    /// the highest-numbered to leave (each gives its claimed blocks back first), within
    /// half a second. The data do not depend on the actor count. To add an actor by hand
    /// instead, start `imitate actor --run DIR`.
    Scale {
        /// The run directory of a run whose launcher (`imitate run`/`resume`) is running.
        run: PathBuf,
        /// Actors to keep alive from now on (1 to 64).
        #[arg(long)]
        actors: usize,
    },
    /// Prepare a run directory without starting anything, for starting roles by hand:
    /// prints the directory; then `imitate learner|expert|actor --run DIR ...`.
    Prepare(RunArgs),
    /// Remove what a run left in shared memory (for runs whose roles were started by hand;
    /// `run` cleans up by itself). Refuses while a process of the run is alive.
    Clean {
        #[arg(long)]
        run: PathBuf,
    },
    /// Evaluate a checkpoint in this process: success rate, returns, final distance.
    Eval(EvalCmd),
    /// Draw one log.csv column of several runs against another into a PNG or SVG, one
    /// line per run or per seed group (their mean with a band of one standard deviation),
    /// e.g. BC against DAgger, or DAgger's return per round over three seeds against the
    /// expert's.
    #[command(alias = "compare")]
    Plot(PlotCmd),
    /// Sweep config values: run a grid of --set values over --seeds, each run its own set
    /// of processes in its own namespace, and write sweep.csv (a row per run: the values,
    /// the seed, the final figures) and sweep.png (the final metric against each value,
    /// mean ± std over the seeds). Run the same command again to go on after an
    /// interruption: finished runs are kept, interrupted ones resumed.
    Sweep(SweepCmd),
    /// Draw a few episodes of a checkpoint (or an env's oracle expert) into an animated
    /// GIF: bodies, joints, target or goal, walls and the effector's trail, with the step,
    /// return and distance on each frame; also prints the episodes' figures.
    Render(RenderCmd),
    /// List the environments with their spaces, limits and success rule; with
    /// --gymnasium, the ids Gymnasium can make in the Python interpreter instead, each
    /// with what imitate reads of it or why it cannot run it.
    Envs(EnvsCmd),
    /// Bring a dataset of another format in as an imitate dataset (`imitate run CONFIG
    /// --dataset DIR` then trains on it).
    #[command(subcommand)]
    Import(ImportCmd),
    /// Write a run's dataset in another format.
    #[command(subcommand)]
    Export(ExportCmd),
    /// Benchmarks: print each figure beside its reference and goal, and write
    /// bench.json and bench.md (medians over repeated runs; never a pass/fail on time).
    Bench(BenchCmd),
    /// One process of a multi-process benchmark (started by `bench`).
    #[command(hide = true)]
    BenchPeer {
        kind: String,
        #[arg(long, default_value_t = 0)]
        index: u32,
        #[arg(long)]
        namespace: Option<String>,
    },
    /// A TCP proxy that delays what it forwards, both ways (`bench bridge` adds latency
    /// between hosts with it: this kernel has no netem).
    #[command(hide = true)]
    BenchProxy {
        #[arg(long)]
        listen: String,
        #[arg(long)]
        to: String,
        #[arg(long)]
        delay_ms: f64,
    },
    /// Role: the learner of a prepared run directory (started by `run`, or by hand).
    Learner {
        /// Run directory holding config.toml and namespace.
        #[arg(long)]
        run: PathBuf,
        /// Go on after the last round in the directory's log.csv (without it, a directory
        /// that already holds rounds is refused).
        #[arg(long)]
        resume: bool,
    },
    /// Role: an expert labeller of a run.
    Expert {
        #[arg(long)]
        run: PathBuf,
        /// Which labeller, 0 .. expert.processes - 1: it labels the blocks b with
        /// b % expert.processes == INDEX.
        #[arg(long, default_value_t = 0)]
        index: u32,
    },
    /// Role: an actor of a run (started by `run`; start one by hand to add an actor to a
    /// live run, which it joins at its first claim).
    Actor {
        #[arg(long)]
        run: PathBuf,
        /// This actor's index (its name, actor-INDEX, in logs/ and to iceoryx2); without
        /// it, the lowest index no live actor of the run has. Which episodes it runs
        /// does not depend on it: actors claim blocks of episodes from the learner.
        #[arg(long)]
        index: Option<u32>,
    },
}

#[derive(Args)]
struct JoinCmd {
    /// The run's bridge, as its --listen says (tcp/HOST:PORT, or tls/HOST:PORT with the
    /// --tls-* files).
    endpoint: String,
    /// Actor processes on this host.
    #[arg(long, default_value_t = 1)]
    actors: u32,
    /// Labeller processes on this host, for this host's rows (the run's own label
    /// the rest): rows then cross already labelled.
    #[arg(long, default_value_t = 0)]
    labellers: u32,
    /// The run's shared secret (the same file as its --secret-file).
    #[arg(long, value_name = "FILE")]
    secret_file: Option<PathBuf>,
    /// TLS: the run's endpoint is tls/HOST:PORT; this host's certificate and key, and
    /// the run's certificate authority.
    #[command(flatten)]
    tls: imitate_launch::TlsArgs,
    /// Join only if this config gives the run's schema (env, dims, policy): a check
    /// that this host is set up for the run it thinks it is.
    #[arg(long, value_name = "CONFIG")]
    config: Option<PathBuf>,
    /// Folder for this host's run directory (<out>/<run name>-joined: its config and
    /// logs).
    #[arg(long, default_value = "runs")]
    out: PathBuf,
    /// Waves of each actor's env slots it keeps claimed ahead (actor.claim_ahead): a
    /// claim's answer crosses both bridges, so a joined actor asks earlier than a local
    /// one (1 to 16). The data do not depend on it.
    #[arg(long, default_value_t = 4)]
    claim_ahead: usize,
    /// Keep trying to reach the run for this many seconds (a join started before the
    /// run listens); 0: try once.
    #[arg(long, value_name = "SECONDS", default_value_t = 0.0)]
    wait: f64,
    /// When the run is lost (nothing heard for 3 s: a partition; or its bridge
    /// restarted), stop this host's roles and join again, trying for --wait seconds,
    /// instead of exiting. Its blocks went to the run's others meanwhile.
    #[arg(long)]
    rejoin: bool,
}

#[derive(Args)]
struct EvalCmd {
    /// A policy.safetensors written by imitate.
    #[arg(required_unless_present = "expert", conflicts_with = "expert")]
    checkpoint: Option<PathBuf>,
    /// Evaluate the oracle expert of this env instead of a checkpoint.
    #[arg(long, value_name = "ENV")]
    expert: Option<String>,
    /// Number of evaluation episodes.
    #[arg(long, default_value_t = 100)]
    episodes: u32,
    /// Seed of the evaluation episodes (runs evaluate with their run.seed; 0 by default).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Envs stepped together.
    #[arg(long, default_value_t = 16)]
    envs: usize,
    /// Sample actions from the policy's distribution instead of its most likely one
    /// (Gaussian: the mean; autoregressive: each dimension's most likely bin). Refused
    /// for diffusion policies, which always sample (from each episode's seeded RNG).
    #[arg(long)]
    sample: bool,
    /// Also write every step to this CSV: episode, step, the observation acted in, the
    /// action, reward, terminated, truncated (episodes interleave; sort to read one).
    #[arg(long, value_name = "FILE")]
    trace: Option<PathBuf>,
    /// Also draw the first episodes into this GIF (see `imitate render`).
    #[arg(long, value_name = "FILE")]
    gif: Option<PathBuf>,
    /// Episodes the GIF shows.
    #[arg(long, default_value_t = 3)]
    gif_episodes: u32,
    /// Draw every k-th state into the GIF (and each episode's last).
    #[arg(long, default_value_t = 1)]
    frame_skip: u32,
}

#[derive(Args)]
struct EnvsCmd {
    /// List Gymnasium's registry in the interpreter with the imitate package (the plain
    /// binary hands the command to it: --python, $IMITATE_PYTHON, python3): each id is
    /// made once to read its spaces.
    #[arg(long)]
    gymnasium: bool,
    /// Only the Gymnasium ids containing this text (e.g. v5, Hopper).
    #[arg(requires = "gymnasium")]
    filter: Option<String>,
    /// The Python interpreter for --gymnasium (default: $IMITATE_PYTHON, then python3).
    #[arg(long, value_name = "PYTHON", requires = "gymnasium")]
    python: Option<PathBuf>,
    /// Read this URDF robot as `[env] urdf = FILE` would and show its reach env's spec
    /// (its actuated joints, ranges and efforts), or why it cannot be used.
    #[arg(long, value_name = "FILE", conflicts_with = "gymnasium")]
    urdf: Option<PathBuf>,
    /// With --urdf: the end effector link (default: the file's last link).
    #[arg(long, value_name = "LINK", requires = "urdf")]
    end_effector: Option<String>,
}

impl EnvsCmd {
    fn run(self) -> anyhow::Result<ExitCode> {
        if let Some(path) = self.urdf {
            return commands::show_urdf(&path, self.end_effector);
        }
        if !self.gymnasium {
            commands::list_envs();
            return Ok(ExitCode::SUCCESS);
        }
        if let Some(p) = &self.python {
            imitate_launch::python_host::use_interpreter(p);
        }
        imitate_launch::python_host::hand_over_for("listing Gymnasium's envs needs Python")?;
        commands::list_gymnasium(self.filter.as_deref())
    }
}

#[derive(Subcommand)]
enum ImportCmd {
    /// A local Minari dataset (Gymnasium's offline-data format; the Python package with
    /// `minari` and `h5py`: the plain binary hands the command to it) as an imitate
    /// dataset: each episode's steps become rows (obs, actions, reward, terminated and
    /// truncated), its last observation the episode's final one. Its env must be one
    /// imitate runs: `imitate/<id>` is ours, any other id a Gymnasium-hosted env
    /// (`gymnasium:<id>`, made once to check its spaces). Refused: dict, tuple or image
    /// observations, discrete actions, episodes whose observations are not one more than
    /// their actions, non-finite values.
    Minari {
        /// The dataset: its folder (holding data/), or its id (NAMESPACE/NAME-v0) in the
        /// local Minari root (--root, else $MINARI_DATASETS_PATH, else ~/.minari/datasets).
        source: String,
        /// The folder to write the imitate dataset to (must not hold one).
        #[arg(long)]
        out: PathBuf,
        /// The local Minari root an id is looked up in.
        #[arg(long, value_name = "ROOT")]
        root: Option<PathBuf>,
        /// The Python interpreter with the imitate package and minari (default:
        /// $IMITATE_PYTHON, then python3 on PATH).
        #[arg(long, value_name = "PYTHON")]
        python: Option<PathBuf>,
    },
}

#[derive(Subcommand)]
enum ExportCmd {
    /// A run's dataset as a Minari dataset that `minari.load_dataset(NAME)` opens (the
    /// Python package with `minari` and `h5py`): one Minari episode per stored episode,
    /// in round order, its observations the rows' and the one it ended in, its actions
    /// the expert's labels (what a clone learns from), rewards, terminations and
    /// truncations those of the executed actions, and infos `round` and `expert_acted`
    /// (whether the executed action was the expert's). The env spec is
    /// `imitate/<id>` for ours, the real id for a Gymnasium-hosted env. A dataset written
    /// before final observations were kept (format 1) is refused.
    Minari {
        /// The run directory (or its dataset/ folder).
        run: PathBuf,
        /// The Minari dataset id, NAMESPACE/NAME-v0 (or NAME-v0).
        #[arg(long)]
        name: String,
        /// The Minari root to write into (default: $MINARI_DATASETS_PATH, else
        /// ~/.minari/datasets).
        #[arg(long, value_name = "ROOT")]
        out: Option<PathBuf>,
        /// The Python interpreter with the imitate package and minari (default:
        /// $IMITATE_PYTHON, then python3 on PATH).
        #[arg(long, value_name = "PYTHON")]
        python: Option<PathBuf>,
    },
    /// A run's dataset as a state-only LeRobot dataset, written by LeRobot's own writer
    /// (the Python package with `lerobot`, or the standalone `lerobot-dataset`, and torch):
    /// one LeRobot episode per stored episode, in round order, frames of
    /// `observation.state`, `action` (the expert's labels), `next.reward`, `next.done`,
    /// `next.truncated`, `expert_acted` and `round`, at the env's control rate. The
    /// format version is the one that package writes (v3.0 for lerobot 0.4).
    Lerobot {
        /// The run directory (or its dataset/ folder).
        run: PathBuf,
        /// The folder to write (must not exist).
        #[arg(long)]
        out: PathBuf,
        /// The dataset's repo id in its metadata (default: imitate/<run name>).
        #[arg(long)]
        repo_id: Option<String>,
        /// The Python interpreter with the imitate package and lerobot (default:
        /// $IMITATE_PYTHON, then python3 on PATH).
        #[arg(long, value_name = "PYTHON")]
        python: Option<PathBuf>,
    },
}

fn path_arg(p: &Option<PathBuf>) -> Option<String> {
    p.as_ref().map(|p| p.to_string_lossy().into_owned())
}

/// Runs `imitate.<module>.<function>(**kwargs)` in the Python package (handing this
/// process to it, with `python` as the interpreter if given).
fn python_command(
    python: Option<PathBuf>,
    why: &str,
    (module, function): (&str, &str),
    kwargs: &[(&str, Option<String>)],
) -> anyhow::Result<ExitCode> {
    if let Some(p) = &python {
        imitate_launch::python_host::use_interpreter(p);
    }
    imitate_launch::python_host::call_python(why, module, function, kwargs)?;
    Ok(ExitCode::SUCCESS)
}

impl ImportCmd {
    fn run(self) -> anyhow::Result<ExitCode> {
        let Self::Minari {
            source,
            out,
            root,
            python,
        } = self;
        python_command(
            python,
            "reading a Minari dataset needs Python (minari)",
            ("imitate._minari", "import_minari"),
            &[
                ("source", Some(source)),
                ("out", path_arg(&Some(out))),
                ("root", path_arg(&root)),
            ],
        )
    }
}

impl ExportCmd {
    fn run(self) -> anyhow::Result<ExitCode> {
        match self {
            Self::Minari {
                run,
                name,
                out,
                python,
            } => python_command(
                python,
                "writing a Minari dataset needs Python (minari)",
                ("imitate._minari", "export_minari"),
                &[
                    ("run", path_arg(&Some(run))),
                    ("name", Some(name)),
                    ("out", path_arg(&out)),
                ],
            ),
            Self::Lerobot {
                run,
                out,
                repo_id,
                python,
            } => python_command(
                python,
                "writing a LeRobot dataset needs Python (lerobot)",
                ("imitate._lerobot", "export_lerobot"),
                &[
                    ("run", path_arg(&Some(run))),
                    ("out", path_arg(&Some(out))),
                    ("repo_id", repo_id),
                ],
            ),
        }
    }
}

#[derive(Args)]
struct PlotCmd {
    /// Runs as RUN_DIR (runs whose config.toml differ only in run.seed, run.name or
    /// run.actors are averaged into one line), NAME=DIR1,DIR2,... (one named line,
    /// their mean), or NAME=RUN_DIR.
    #[arg(required = true)]
    runs: Vec<String>,
    /// The log.csv column along y (e.g. success_rate, test_return_mean, train_loss).
    #[arg(long, alias = "metric", default_value = "success_rate")]
    y: String,
    /// The log.csv column along x (default: env_steps, or round for runs without).
    #[arg(long)]
    x: Option<String>,
    /// A dashed horizontal line NAME=VALUE (repeatable), e.g. --level expert=3400.
    #[arg(long = "level", value_name = "NAME=VALUE")]
    levels: Vec<String>,
    /// The picture to write: .png, or .svg (its text stays text).
    #[arg(long, default_value = "plot.png")]
    out: PathBuf,
    /// Title above the chart.
    #[arg(long, default_value = "")]
    title: String,
    /// Width and height in pixels.
    #[arg(long, default_value = "900x560", value_parser = parse_size)]
    size: (u32, u32),
}

#[derive(Args)]
struct SweepCmd {
    /// The experiment config the values are set in.
    config: PathBuf,
    /// FIELD=V1,V2,... (repeatable: the grid is every combination). FIELD is a dotted
    /// config path (train.lr, policy.hidden, algorithm.rounds); values are TOML
    /// (3e-4, true, [64,64], or a bare word for a string). Checked before anything
    /// starts.
    #[arg(long = "set", value_name = "FIELD=V1,V2,...", required = true)]
    sets: Vec<String>,
    /// Seeds each point runs with (default: the config's run.seed).
    #[arg(long, value_delimiter = ',')]
    seeds: Option<Vec<u64>>,
    /// The sweep's folder (default: sweeps/<run.name>).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Runs at once (each with its own learner, expert and actors).
    #[arg(long, default_value_t = 1)]
    parallel: usize,
    /// Actors of each run (overrides run.actors; the data do not depend on it).
    #[arg(long)]
    actors: Option<usize>,
    /// The log.csv column sweep.png draws (its last round's value).
    #[arg(long, default_value = "success_rate")]
    metric: String,
}

#[derive(Args)]
struct RenderCmd {
    /// A policy.safetensors written by imitate.
    #[arg(required_unless_present = "expert", conflicts_with = "expert")]
    checkpoint: Option<PathBuf>,
    /// Draw the oracle expert of this env instead of a checkpoint.
    #[arg(long, value_name = "ENV")]
    expert: Option<String>,
    /// Episodes drawn, one after another.
    #[arg(long, default_value_t = 3)]
    episodes: u32,
    /// Seed of the episodes (as `imitate eval --seed`: the same episodes).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// The GIF to write.
    #[arg(long, default_value = "episodes.gif")]
    out: PathBuf,
    /// Draw every k-th state (and each episode's last).
    #[arg(long, default_value_t = 1)]
    frame_skip: u32,
    /// Width of the GIF in pixels (64 to 2048; the height follows the env's view).
    #[arg(long, default_value_t = 400)]
    width: u32,
    /// Sample actions from the policy's distribution (as `imitate eval --sample`).
    #[arg(long)]
    sample: bool,
}

#[derive(Args)]
struct BenchCmd {
    /// all, env, wire, weights, learner, scaling, faults, labellers, e2e, ppo, bridge or python (the
    /// last needs --python).
    #[arg(default_value = "all")]
    which: String,
    /// Short runs: proves the benchmarks work, figures are noisier.
    #[arg(long)]
    quick: bool,
    /// The smallest runs: only checks that every benchmark runs end to end (what the
    /// test suite does); the figures measure nothing, and the outputs say so.
    #[arg(long, conflicts_with = "quick")]
    smoke: bool,
    /// Folder for bench.json, bench.md and the runs benchmarks start.
    #[arg(long, default_value = "target/bench")]
    out: PathBuf,
    /// Also write the table, with the machine's load, to this Markdown file
    /// (e.g. BENCHMARKS.md).
    #[arg(long)]
    markdown: Option<PathBuf>,
    /// Measure the Python peers (PyTorch, Gymnasium) in this run with this Python: a
    /// venv made by `bench/python/setup.sh VENV`, or an interpreter. Without it, peer
    /// figures are quoted, with no ratio and no verdict.
    #[arg(long, value_name = "VENV_OR_PYTHON")]
    python: Option<PathBuf>,
}

/// `WIDTHxHEIGHT` in pixels.
fn parse_size(s: &str) -> Result<(u32, u32), String> {
    let (w, h) = s
        .split_once('x')
        .ok_or_else(|| format!("`{s}`: expected WIDTHxHEIGHT, e.g. 900x560"))?;
    let n = |v: &str| {
        v.trim()
            .parse::<u32>()
            .map_err(|_| format!("`{s}`: expected WIDTHxHEIGHT, e.g. 900x560"))
    };
    Ok((n(w)?, n(h)?))
}

/// The error and its causes, once each: library errors already name their cause in
/// their message, so a cause whose text is already shown is not repeated.
fn report(e: &anyhow::Error) -> String {
    let mut out = String::new();
    for cause in e.chain() {
        let text = cause.to_string();
        if !out.contains(&text) {
            if !out.is_empty() {
                out.push_str(": ");
            }
            out.push_str(&text);
        }
    }
    out
}

/// The exit status of a command as a number (what `main` exits with).
fn status_of(code: ExitCode) -> u8 {
    [0, 1, roles::EXIT_SIGNALLED, roles::EXIT_LEARNER_GONE]
        .into_iter()
        .find(|&c| ExitCode::from(c) == code)
        .unwrap_or(1)
}

/// Runs the command line `args` (the program name first, as `std::env::args_os`) and
/// returns its exit status: 0 done, 1 failed (the error printed on stderr), 2 a usage
/// error, 130 interrupted. `--help` and `--version` print and return 0.
pub fn cli<I, T>(args: I) -> u8
where
    I: IntoIterator<Item = T>,
    T: Into<std::ffi::OsString> + Clone,
{
    let cli = match Cli::try_parse_from(args) {
        Ok(c) => c,
        Err(e) => {
            let _ = e.print();
            return e.exit_code().clamp(0, 255) as u8;
        }
    };
    match dispatch(cli.command) {
        Ok(code) => status_of(code),
        Err(e) => {
            eprintln!("error: {}", report(&e));
            1
        }
    }
}

/// How [`run`] ended.
#[derive(Debug)]
pub struct RunOutcome {
    /// The exit status `imitate run` would have (see [`cli`]).
    pub status: u8,
    /// The run directory, once it was made.
    pub dir: Option<PathBuf>,
    /// The error, as `imitate run` prints it after `error: `.
    pub error: Option<String>,
}

/// `imitate run ARGS...` (the arguments after `run`), returning the run directory with
/// the status; a usage error's text is in `error` (status 2), as is a failed run's.
pub fn run<I, T>(args: I) -> RunOutcome
where
    I: IntoIterator<Item = T>,
    T: Into<std::ffi::OsString> + Clone,
{
    let argv = ["imitate".into(), "run".into()]
        .into_iter()
        .chain(args.into_iter().map(Into::into));
    let failed = |status, error: String| RunOutcome {
        status,
        dir: None,
        error: Some(error),
    };
    let (args, mode, bridge) = match Cli::try_parse_from(argv) {
        Ok(Cli {
            command: Command::Run { args, mode, bridge },
        }) => (args, mode, bridge),
        Ok(_) => unreachable!("the command line starts with `run`"),
        Err(e) => return failed(2, e.render().to_string().trim_end().to_owned()),
    };
    if let Err(e) = imitate_policy::kernel::check_env() {
        return failed(1, e);
    }
    let mut dir = None;
    match launcher::run_reporting(&args, mode.mode(), &bridge, &mut dir) {
        Ok(code) => RunOutcome {
            status: status_of(code),
            dir,
            error: None,
        },
        Err(e) => RunOutcome {
            dir,
            ..failed(1, report(&e))
        },
    }
}

fn dispatch(command: Command) -> anyhow::Result<ExitCode> {
    // IMITATE_KERNEL names a path this CPU cannot run (or none): said before anything.
    imitate_policy::kernel::check_env().map_err(anyhow::Error::msg)?;
    // A run directory whose config needs Python (its roles are Python processes): the
    // command is the Python package's, handed to it from the plain binary.
    match &command {
        Command::Prepare(args) => python_config(&args.config)?,
        Command::Clean { run }
        | Command::Scale { run, .. }
        | Command::Learner { run, .. }
        | Command::Expert { run, .. }
        | Command::Actor { run, .. } => python_config(&run.join("config.toml"))?,
        _ => {}
    }
    match command {
        Command::Run { args, mode, bridge } => launcher::run(&args, mode.mode(), &bridge),
        Command::Prepare(args) => launcher::prepare(&args).map(|run| {
            say!("{}", run.path.display());
            ExitCode::SUCCESS
        }),
        Command::Clean { run } => commands::clean(&run),
        Command::Scale { run, actors } => launcher::scale(&run, actors).map(|()| ExitCode::SUCCESS),
        Command::Resume {
            run,
            actors,
            mode,
            bridge,
        } => launcher::resume(&run, actors, mode.mode(), &bridge),
        Command::Join(c) => c.run(),
        Command::Secret { file } => secret(&file),
        Command::Certs { dir, hosts } => certs(&dir, &hosts),
        Command::Bridge {
            run,
            listen,
            secret_file,
            tls,
        } => roles::bridge(&run, &listen, secret_file.as_deref(), &tls),
        Command::Eval(c) => c.run(),
        Command::Render(c) => c.run(),
        Command::Sweep(c) => c.run(),
        Command::Plot(c) => c.run(),
        Command::Envs(c) => c.run(),
        Command::Import(c) => c.run(),
        Command::Export(c) => c.run(),
        Command::Bench(c) => c.run(),
        Command::BenchProxy {
            listen,
            to,
            delay_ms,
        } => imitate_bench::netns::proxy(
            &listen,
            &to,
            std::time::Duration::from_secs_f64(delay_ms.max(0.0) / 1000.0),
        )
        .map(|()| ExitCode::SUCCESS),
        Command::BenchPeer {
            kind,
            index,
            namespace,
        } => imitate_bench::peer(&kind, index, namespace.as_deref()).map(|_| ExitCode::SUCCESS),
        Command::Learner { run, resume } => roles::learner(&run, resume),
        Command::Expert { run, index } => roles::expert(&run, index),
        Command::Actor { run, index } => roles::actor(&run, index),
    }
}

/// Hands this process to the Python package if the config at `path` needs Python (one
/// that does not load is the command's own to report).
fn python_config(path: &std::path::Path) -> anyhow::Result<()> {
    match imitate_config::Config::load(path) {
        Ok(config) => imitate_launch::python_host::hand_over(&config),
        Err(_) => Ok(()),
    }
}

/// `imitate secret FILE`.
#[cfg(feature = "hosts")]
fn secret(file: &std::path::Path) -> anyhow::Result<ExitCode> {
    joined_host::write_secret(file)?;
    say!(
        "wrote a secret to {} (owner-only): copy it to every host, and give it to `imitate \
         run --listen` and `imitate join` as --secret-file",
        file.display()
    );
    Ok(ExitCode::SUCCESS)
}

#[cfg(not(feature = "hosts"))]
fn secret(_: &std::path::Path) -> anyhow::Result<ExitCode> {
    anyhow::bail!(imitate_launch::NO_HOSTS)
}

/// `imitate certs DIR --host NAME...`.
#[cfg(feature = "hosts")]
fn certs(dir: &std::path::Path, hosts: &[String]) -> anyhow::Result<ExitCode> {
    for f in joined_host::make_certs(dir, hosts)? {
        say!("wrote {}", f.display());
    }
    say!(
        "give each host {} and its own HOST.pem and HOST.key: --tls-ca, --tls-cert, \
         --tls-key on `imitate run --listen tls/HOST:PORT` and `imitate join tls/HOST:PORT`",
        dir.join("ca.pem").display()
    );
    Ok(ExitCode::SUCCESS)
}

#[cfg(not(feature = "hosts"))]
fn certs(_: &std::path::Path, _: &[String]) -> anyhow::Result<ExitCode> {
    anyhow::bail!(imitate_launch::NO_HOSTS)
}

impl JoinCmd {
    #[cfg(not(feature = "hosts"))]
    fn run(self) -> anyhow::Result<ExitCode> {
        anyhow::bail!(imitate_launch::NO_HOSTS)
    }

    #[cfg(feature = "hosts")]
    fn run(self) -> anyhow::Result<ExitCode> {
        joined_host::join(&joined_host::JoinArgs {
            claim_ahead: self.claim_ahead,
            rejoin: self.rejoin,
            wait: std::time::Duration::from_secs_f64(self.wait.clamp(0.0, 86_400.0)),
            endpoint: &self.endpoint,
            actors: self.actors,
            labellers: self.labellers,
            secret_file: self.secret_file.as_deref(),
            tls: &self.tls,
            config: self.config.as_deref(),
            out: &self.out,
        })
    }
}

impl EvalCmd {
    fn run(self) -> anyhow::Result<ExitCode> {
        let options = imitate_actor::EvalOptions {
            episodes: self.episodes,
            seed: self.seed,
            envs: self.envs,
            trace: self.trace.as_deref(),
            watch: 0,
            progress: None,
        };
        let gif = self.gif.as_deref().map(|path| render::GifArgs {
            path,
            episodes: self.gif_episodes,
            frame_skip: self.frame_skip,
            width: 400,
        });
        commands::eval_of(
            self.checkpoint.as_deref(),
            self.expert.as_deref(),
            self.sample,
            options,
            gif,
        )
    }
}

impl RenderCmd {
    fn run(self) -> anyhow::Result<ExitCode> {
        let options = imitate_actor::EvalOptions {
            episodes: self.episodes,
            seed: self.seed,
            envs: 16,
            trace: None,
            watch: 0,
            progress: None,
        };
        let gif = render::GifArgs {
            path: &self.out,
            episodes: self.episodes,
            frame_skip: self.frame_skip,
            width: self.width,
        };
        commands::eval_of(
            self.checkpoint.as_deref(),
            self.expert.as_deref(),
            self.sample,
            options,
            Some(gif),
        )
    }
}

impl SweepCmd {
    fn run(self) -> anyhow::Result<ExitCode> {
        sweep::sweep(&imitate_experiments::sweep::SweepArgs {
            config: &self.config,
            sets: &self.sets,
            seeds: self.seeds.as_deref(),
            out: self.out.as_deref(),
            parallel: self.parallel,
            actors: self.actors,
            metric: &self.metric,
        })
    }
}

impl PlotCmd {
    fn run(self) -> anyhow::Result<ExitCode> {
        let groups = imitate_experiments::plot::plot(&imitate_experiments::plot::PlotArgs {
            runs: &self.runs,
            y: &self.y,
            x: self.x.as_deref(),
            levels: &self.levels,
            out: &self.out,
            title: &self.title,
            size: self.size,
        })?;
        let lines: Vec<String> = groups
            .iter()
            .map(|g| format!("{} ({} run(s))", g.name, g.dirs.len()))
            .collect();
        say!(
            "wrote {} ({} line(s): {})",
            self.out.display(),
            groups.len(),
            lines.join(", ")
        );
        Ok(ExitCode::SUCCESS)
    }
}

impl BenchCmd {
    fn run(self) -> anyhow::Result<ExitCode> {
        let settings = imitate_bench::Settings::new(self.quick, self.out, self.python);
        let settings = if self.smoke {
            settings.smoke()
        } else {
            settings
        };
        imitate_bench::run_and_report(&self.which, settings, self.markdown)?;
        Ok(ExitCode::SUCCESS)
    }
}
