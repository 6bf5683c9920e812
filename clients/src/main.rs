fn main() -> std::process::ExitCode {
    wmunit_cli::main_with_args(std::env::args_os())
}
