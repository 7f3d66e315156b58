//! The `posetrack` binary: all the work is in the library's [`posetrack::cli`].

/// mimalloc instead of glibc's malloc for the service: at 1000 gateways x 100 Hz the service
/// allocates a few buffers per message on the connection threads and frees many of them on the
/// writer's thread, and glibc's malloc and free were about 7 % of the server's CPU (perf).
/// Set here, for the binary only: the library and its tests keep the system allocator (the
/// memory tests count allocations with their own).
#[global_allocator]
static ALLOC: mimalloc::MiMalloc = mimalloc::MiMalloc;

fn main() -> std::process::ExitCode {
    posetrack::cli::main()
}
