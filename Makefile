# The project's front door in this environment. Every target sets itself up first.
.PHONY: setup setup-viewer setup-ros2-tools demo test test-core lock lock-viewer lock-ros2tools clean

setup:
	@bash tools/setup.sh

# The optional rerun web viewer (./omni view --rerun), about 700 MB: never part of setup or test.
setup-viewer: setup
	@bash tools/setup_viewer.sh

# The official ros2 launch/run/param/topic/node, built from their Jazzy sources in SRC
# (make setup-ros2-tools SRC=DIR): never part of setup or test.
setup-ros2-tools: setup
	@bash tools/install_ros2_tools.sh "$(SRC)"

demo: setup
	@./omni demo

# Spread over the machine's cores (pytest-xdist), a test file to a worker: a file's shared
# runs are made once. One test or file by hand: ./omni exec python -m pytest PATH.
test: setup
	@./omni exec python -m pytest -n auto --dist loadfile src/modelo_omnidireccional/test

# The numpy-only core, without DDS: seconds.
test-core: setup
	@./omni exec python -m pytest src/modelo_omnidireccional/test/core

# Re-resolve requirements/*.in into requirements/jazzy.lock (needs the registry).
lock:
	@python3.11 tools/lock.py

# Re-resolve requirements/rerun.in into requirements/rerun.lock, on top of jazzy.lock.
lock-viewer:
	@python3.11 tools/lock.py --extra rerun

# Re-resolve requirements/ros2tools.in into requirements/ros2tools.lock, on top of jazzy.lock.
lock-ros2tools:
	@python3.11 tools/lock.py --extra ros2tools

clean:
	rm -rf build install log .venv .ros2-tools
