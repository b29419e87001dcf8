#!/bin/sh
# Runs this swarm until its simulator (the bounded job) exits, and exits with the simulator's status
# (0 run complete, 1 run INCOMPLETE, 2 an error, 130 interrupted). Detached, with the logs followed, so
# that a container which crashes is brought back by its restart policy: `up --exit-code-from simulator`
# would stop every container as soon as any one exits. At the end, or on Ctrl-C, every container is
# stopped (SIGTERM: the recorder closes its file); `docker compose down` removes them.
#   COMPOSE="docker-compose" ./run.sh    chooses the tool (default: docker compose if installed)
#   COMPOSE_PROJECT_NAME=NAME ./run.sh   the project's name (default: this folder's)
set -u
cd "$(dirname "$0")"
if [ -z "${COMPOSE:-}" ]; then
    if docker compose version >/dev/null 2>&1; then COMPOSE="docker compose"; else COMPOSE="docker-compose"; fi
fi
$COMPOSE up --detach "$@" || exit $?
$COMPOSE logs --follow --no-color & logs=$!
waiter=""
stop() {
    [ -n "$waiter" ] && kill $waiter 2>/dev/null
    $COMPOSE stop >/dev/null 2>&1  # each service's stop_grace_period
    # the log follower ends with the last container; 10 s at most, and nothing of this script outlives it
    i=0
    while kill -0 $logs 2>/dev/null && [ $i -lt 10 ]; do sleep 1; i=$((i + 1)); done
    kill $logs 2>/dev/null
    wait $logs 2>/dev/null
}
trap 'trap - INT TERM; echo "run.sh: interrupted: stopping the swarm" >&2; stop; exit 130' INT TERM
sim=$($COMPOSE ps -q simulator)
if [ -z "$sim" ]; then
    echo "run.sh: no simulator container in this project" >&2; stop; exit 2
fi
docker wait "$sim" >/dev/null & waiter=$!
wait $waiter
status=$(docker inspect --format '{{.State.ExitCode}}' "$sim")
echo "run.sh: the simulator exited with status $status: stopping the swarm" >&2
stop
exit "$status"
