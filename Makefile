# The project's front door in this environment. Every target sets itself up first.
.PHONY: setup setup-viewer demo test test-core lock lock-viewer clean

setup:
	@bash tools/setup.sh

# The optional rerun web viewer (./omni view --rerun), about 700 MB: never part of setup or test.
setup-viewer: setup
	@bash tools/setup_viewer.sh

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

# Re-resolve requirements/rerun.in into requirements/rerun.lock, on top of jazzy.lock.
lock-viewer:
	@python3.11 tools/lock.py --extra rerun

clean:
	rm -rf build install log .venv
