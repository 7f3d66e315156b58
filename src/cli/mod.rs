//! The `posetrack` command line: argument parsing (clap) and the subcommands. Each subcommand is a
//! thin shell over [`crate::protocols`], [`crate::core`] and [`crate::http`]; nothing numeric happens
//! here.

mod calibrate;
mod demo;
mod eval;
mod import;
mod posture;
mod serve;
mod track;
mod train;
mod zupt;

use clap::{Parser, Subcommand};
use std::process::ExitCode;

/// Position and posture tracking from body-worn inertial sensors.
#[derive(Debug, Parser)]
#[command(name = "posetrack", version, about)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

/// The subcommands.
#[derive(Debug, Subcommand)]
pub enum Command {
    /// Train on some trials and evaluate on others, against double integration.
    Eval(eval::EvalArgs),
    /// Turn a mocap file into a capture session with virtual sensors (or convert a session file).
    Import(import::ImportArgs),
    /// Compute the sensor-to-segment calibration of a recording (standing interval and walk).
    Calibrate(calibrate::CalibrateArgs),
    /// Train a model on calibration sessions (or the S16 trials) and write it as JSON.
    Train(train::TrainArgs),
    /// Track a session without ground truth offline with a trained model and write the track
    /// (CSV, JSON or GeoJSON).
    Track(track::TrackArgs),
    /// Run the HTTP and WebSocket service on a SQLite database.
    Serve(serve::ServeArgs),
    /// Manage access tokens.
    #[command(subcommand)]
    Token(serve::TokenCommand),
    /// Start the service on a fresh database, train on the protocol-L trials and replay the long
    /// walks through the gateway socket, for the dashboard.
    Demo(demo::DemoArgs),
    /// Print the OpenAPI document (`posetrack openapi > openapi/openapi.json`).
    Openapi,
    /// A foot unit's trajectory from its raw gyroscope and accelerometer (zero-velocity-aided
    /// inertial navigation): distance walked, final displacement, stance.
    Zupt(zupt::ZuptArgs),
    /// The posture classifier (standing, walking, running, crouching, crawling, lying) on
    /// labelled intervals of the real recordings: its confusion matrix.
    Posture(posture::PostureArgs),
}

/// Runs the command line with the process arguments.
pub fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Eval(a) => eval::run(a),
        Command::Import(a) => import::run(a),
        Command::Calibrate(a) => calibrate::run(a),
        Command::Train(a) => train::run(a),
        Command::Track(a) => track::run(a),
        Command::Serve(a) => serve::serve(a),
        Command::Token(c) => serve::token(c),
        Command::Openapi => serve::openapi(),
        Command::Demo(a) => demo::run(a),
        Command::Zupt(a) => zupt::run(a),
        Command::Posture(a) => posture::run(a),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::FAILURE
        }
    }
}
