# The project's front door in this environment. Every target sets itself up first.
.PHONY: setup demo test test-core lock clean

setup:
	@bash tools/setup.sh

demo: setup
	@./omni demo

test: setup
	@./omni exec python -m pytest src/modelo_omnidireccional/test

# The numpy-only core, without DDS: seconds.
test-core: setup
	@./omni exec python -m pytest src/modelo_omnidireccional/test/core

# Re-resolve requirements/*.in into requirements/jazzy.lock (needs the registry).
lock:
	@python3.11 tools/lock.py

clean:
	rm -rf build install log .venv
