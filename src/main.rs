//! The `nbagent` binary: parse the command line and hand over to the library.

fn main() {
    std::process::exit(nbagent::cli::main());
}
