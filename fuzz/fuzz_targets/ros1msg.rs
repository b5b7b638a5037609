#![no_main]
libfuzzer_sys::fuzz_target!(|data: &[u8]| pipeline_fuzz::run_target("ros1msg", data));
