//! The `posetrack` binary: all the work is in the library's [`posetrack::cli`].

fn main() -> std::process::ExitCode {
    posetrack::cli::main()
}
