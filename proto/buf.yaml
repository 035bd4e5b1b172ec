# buf configuration for the INSIGHT wire contract (module root: this folder, proto/).
#
#   buf lint proto                                    # from the repository root
#   buf breaking proto --against <folder with the released insight/v1/help.proto>
#
# tests/server/test_buf.py runs both (breaking against the first released proto and the last
# release before stateless episodes) and also freezes the exact list of findings the exceptions
# below silence, so a NEW message, field, enum or RPC that breaks buf's default rules still fails.
version: v2
lint:
  # buf's default rule set.
  use:
    - STANDARD
  # insight.v1 is released: robots, tests and recordings depend on these names, so the findings
  # are documented exceptions, not renames. Each is scoped to the one released file (a future
  # file or package, e.g. insight/v2, gets the full rule set).
  ignore_only:
    # The enum is `DType`, so buf wants `D_TYPE_UNSPECIFIED` / `D_TYPE_FLOAT32`; the released
    # values are `DTYPE_UNSPECIFIED` / `DTYPE_FLOAT32` (2 findings). Renaming an enum value is
    # wire-safe in binary but breaks JSON (enums are encoded by name) and every caller.
    ENUM_VALUE_PREFIX:
      - insight/v1/help.proto
    # `StepRequest` / `StepReply` are shared by `ScoreStep` and `StreamSteps` on purpose: the same
    # messages travel over gRPC (unary and streaming) and Zenoh (4 findings).
    RPC_REQUEST_RESPONSE_UNIQUE:
      - insight/v1/help.proto
    # `StepRequest` is not `ScoreStepRequest` / `StreamStepsRequest` (2 findings): see above,
    # one request message for both RPCs and for Zenoh.
    RPC_REQUEST_STANDARD_NAME:
      - insight/v1/help.proto
    # The released responses are named `...Reply` or after what they are, not `<Rpc>Response`:
    # StepReply (ScoreStep, StreamSteps), StartEpisodeReply, EpisodeSummary (EndEpisode),
    # ModelInfo (GetModelInfo), ReloadModelReply, LabelStepsReply (7 findings).
    RPC_RESPONSE_STANDARD_NAME:
      - insight/v1/help.proto
breaking:
  # WIRE_JSON, not FILE/PACKAGE: what must not break is what is on the wire, the protobuf binary
  # encoding (gRPC and Zenoh) and its JSON mapping (field and enum value names are the JSON keys
  # and values, e.g. in recordings and debugging tools). Renaming or moving things that only the
  # generated Python sees (message names, file options) is a code change caught by
  # tests/server/test_codegen.py and the type checks, not a wire break. FILE would also flag the
  # deliberate removal of StepReply field 14 `replayed`, whose number and name are reserved.
  use:
    - WIRE_JSON
