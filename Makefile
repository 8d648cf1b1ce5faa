# dcubed_ros: `make demo` runs the demo, `make test` runs the tests; both set up .venv first if needed.
#   make setup                   create/update .venv (idempotent; a no-op when nothing changed)
#   make test                    run all tests (one pytest process per test file: tools/run_tests.sh)
#   make test TESTS=test/test_interfaces.py PYTEST_ARGS="-x -k action"   run some tests, with pytest options
#   make demo                    run `dcubed demo` from .venv
#   make clean                   remove .venv and build outputs

# Override on the command line (make VENV=/path/venv); an exported VENV in the environment is ignored.
VENV        := .venv
TESTS       := test
PYTHON      ?= python3
PYTEST_ARGS ?=

.PHONY: setup test demo clean

setup:
	@DCUBED_VENV="$(VENV)" PYTHON="$(PYTHON)" tools/setup_env.sh

test: setup
	@tools/run_tests.sh "$(VENV)/bin/python" "$(PYTEST_ARGS)" $(TESTS)

demo: setup
	$(VENV)/bin/dcubed demo

clean:
	rm -rf $(VENV) build install log .pytest_cache dcubed_ros.egg-info
