# colcon settings of this workspace (scripts/setup.sh passes it as COLCON_DEFAULTS_FILE).
build:
  base-paths: ["../src"]
  build-base: build
  install-base: install
  event-handlers: ["console_cohesion-", "summary-", "status-"]
  cmake-args: ["-DBUILD_TESTING=OFF", "-Wno-dev"]
