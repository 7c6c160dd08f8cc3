# acch-servo as containers: the same topology as `acch-servo train` (a zenoh router, the
# learner, N simulation actors, the monitor), every service on the host's network with zenoh on
# 127.0.0.1, so nothing leaves the machine.
#
#   docker compose up -d --build                      (or docker-compose 1.29: same verbs)
#   docker compose up -d --scale sim_actor=4          (each replica takes its share of the rolls)
#   docker compose exec monitor acch-servo watch --run-id compose --secrets /runs/compose/secrets   (live status)
#   docker compose down                               (the learner checkpoints on SIGTERM)
#
# Settings: environment variables (or a .env file beside this one; see .env.example), each with
# its default below, in this one block. Results land in ${ACCH_RUNS}/${ACCH_RUN_ID}/.
# Several hosts: docs/deployment.md.

x-settings: &settings
  ACCH_RUN_ID: ${ACCH_RUN_ID:-compose}              # every zenoh key lives under acchservo/<run id>/
  ACCH_ROUTER: ${ACCH_ROUTER:-tcp/127.0.0.1:7447}   # where the learner, actors and monitor connect
  ACCH_ROUTER_LISTEN: ${ACCH_ROUTER_LISTEN:-tcp/127.0.0.1:7447}   # where the router listens
  ACCH_ALGO: ${ACCH_ALGO:-hindsight}                # hindsight | dyna | q | mc (services/recipes.py)
  ACCH_SEED: ${ACCH_SEED:-0}
  ACCH_TASK: ${ACCH_TASK:-precise}                  # precise: the object anywhere near its place, the pose to a fraction of a step; paper
  ACCH_PLACEMENT_RADIUS_MM: ${ACCH_PLACEMENT_RADIUS_MM:-}   # precise: how far from its place the object stands; empty: the arm's room (40 mm)
  ACCH_OBJECT: ${ACCH_OBJECT:-milk-pack}            # a built-in object, or your own folder put in ${ACCH_RUNS}: /runs/FOLDER
  ACCH_NOISE_DEG: ${ACCH_NOISE_DEG:-0.5}            # joint noise sigma of the actors
  ACCH_STEP_COST: ${ACCH_STEP_COST:-0.03}           # the task's cost per step; 0 (the paper's rewards) for q and mc
  ACCH_LIGHT_RANDOMIZE: ${ACCH_LIGHT_RANDOMIZE:-0.35:1.6:1.8}   # a random light each episode, LOW:HIGH:RATIO, or off
  ACCH_EPSILON_EPISODES: ${ACCH_EPSILON_EPISODES:-50}   # episodes of falling exploration per replica: 200 dyna, 1000 q and mc
  ACCH_CAMERA_RANDOMIZE: ${ACCH_CAMERA_RANDOMIZE:-real}   # a random camera and placement each episode, or off
  ACCH_SMOOTHING_PX: ${ACCH_SMOOTHING_PX:-1.5}      # blur before labelling (sigma, px); 0 for dyna, q and mc
  ACCH_TONE_CORRECTION: ${ACCH_TONE_CORRECTION:-on}  # undo the camera's tone curve before labelling; off for dyna, q and mc
  ACCH_ACTOR_EPISODES: ${ACCH_ACTOR_EPISODES:-}     # episodes per actor replica; empty: until stopped
  ACCH_CHECKPOINT_EVERY: ${ACCH_CHECKPOINT_EVERY:-30}   # seconds between learner checkpoints
  ACCH_LEARNER_ARGS: ${ACCH_LEARNER_ARGS:-}         # extra learner flags, e.g. --alpha 0.3
  ACCH_ACTOR_KEYS: ${ACCH_ACTOR_KEYS:-8}            # actor keys in the run's secrets: the most sim_actor replicas
  ACCH_SERVO_CACHE: /runs/cache                     # palette and compiled kernels, shared by all
  NUMBA_CACHE_DIR: /runs/cache/numba

x-service: &service
  image: ${ACCH_IMAGE:-acch-servo:latest}
  build:                                            # one image for all four; built once, then cached
    context: .
    network: host
    args:
      BASE_IMAGE: ${BASE_IMAGE:-python:3.11-slim}   # no registry? docker/base-image.sh makes a local one
  network_mode: host
  environment: *settings
  volumes:
    - ${ACCH_RUNS:-./runs}:/runs                    # the run folder: checkpoints, status JSONL, figures
  # every service logs in to the router and signs as itself with the run's secrets, made by the
  # first service to start (in ${ACCH_RUNS}/<run id>/secrets, mode 0700; services/secrets.py)
  entrypoint:
    - sh
    - -c
    - >-
      acch-servo secrets --out "/runs/$$ACCH_RUN_ID/secrets" --run-id "$$ACCH_RUN_ID"
      --actors "$$ACCH_ACTOR_KEYS" --if-missing && exec sh -c "$$0"
  stop_grace_period: 60s
  # a service that dies unexpectedly starts again (the learner with --resume: its command adds it
  # when a checkpoint is there; actors keep what the learner has not checkpointed, on disk, and send
  # it again, a restarted actor too)
  restart: on-failure:5

services:
  router:
    <<: *service
    command: ['exec acch-servo router -l "$$ACCH_ROUTER_LISTEN" --run-id "$$ACCH_RUN_ID" --secrets "/runs/$$ACCH_RUN_ID/secrets"']

  learner:
    <<: *service
    depends_on: [router]
    command:
      - >-
        exec acch-servo learner --out "/runs/$$ACCH_RUN_ID" --algo "$$ACCH_ALGO" --seed "$$ACCH_SEED"
        --checkpoint-every "$$ACCH_CHECKPOINT_EVERY"
        $$( [ -f "/runs/$$ACCH_RUN_ID/checkpoint.msgpack" ] && echo --resume )
        -e "$$ACCH_ROUTER" --run-id "$$ACCH_RUN_ID" --secrets "/runs/$$ACCH_RUN_ID/secrets" $$ACCH_LEARNER_ARGS

  sim_actor:
    <<: *service
    depends_on: [router, learner]
    command:
      - >-
        exec acch-servo actor --actor-index auto --object "$$ACCH_OBJECT" --task "$$ACCH_TASK" --seed "$$ACCH_SEED" --noise-deg "$$ACCH_NOISE_DEG"
        --step-cost "$$ACCH_STEP_COST" --light-randomize "$$ACCH_LIGHT_RANDOMIZE"
        --epsilon-episodes "$$ACCH_EPSILON_EPISODES" --camera-randomize "$$ACCH_CAMERA_RANDOMIZE"
        --smoothing-px "$$ACCH_SMOOTHING_PX" --tone-correction "$$ACCH_TONE_CORRECTION"
        $${ACCH_PLACEMENT_RADIUS_MM:+--placement-radius-mm "$$ACCH_PLACEMENT_RADIUS_MM"} $${ACCH_ACTOR_EPISODES:+--episodes "$$ACCH_ACTOR_EPISODES"} --outbox-dir "/runs/$$ACCH_RUN_ID/outbox"
        -e "$$ACCH_ROUTER" --run-id "$$ACCH_RUN_ID" --secrets "/runs/$$ACCH_RUN_ID/secrets"

  monitor:
    <<: *service
    depends_on: [router]
    command: ['exec acch-servo monitor --out "/runs/$$ACCH_RUN_ID" -e "$$ACCH_ROUTER" --run-id "$$ACCH_RUN_ID" --secrets "/runs/$$ACCH_RUN_ID/secrets"']
