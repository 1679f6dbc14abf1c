fn main() -> std::process::ExitCode {
    tcfm_pipeline::cli::main()
}
