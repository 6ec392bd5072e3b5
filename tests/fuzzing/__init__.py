"""The reader fuzzer (``make fuzz``): it drives the real command line in-process, so it lives with
the tests, outside the library (no library code imports the CLI). Run it from the repository root
as ``PYTHONPATH=tests python -m fuzzing.fuzz``."""
