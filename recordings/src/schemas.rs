//! JSON Schemas of the JSON channels, so Foxglove can show field names and types.

pub const TABLE_STATE_SCHEMA_NAME: &str = "ratectl.TableState";
pub const PROCEDURE_EVENT_SCHEMA_NAME: &str = "ratectl.ProcedureEvent";
pub const IMU_STATUS_SCHEMA_NAME: &str = "ratectl.ImuStatus";

pub const IMU_STATUS_SCHEMA: &str = r#"{
  "$schema": "https://json-schema.org/draft/2020-12/schema",
  "title": "ratectl.ImuStatus",
  "description": "IMU temperature and DIAG_STAT from this sample on, until the next status message",
  "type": "object",
  "properties": {
    "sample": { "type": "integer", "minimum": 0, "description": "unwrapped IMU sample counter" },
    "temperature_c": { "type": "number" },
    "diag": { "type": "integer", "minimum": 0, "maximum": 65535 }
  },
  "required": ["sample", "temperature_c", "diag"]
}"#;

pub const TABLE_STATE_SCHEMA: &str = r#"{
  "$schema": "https://json-schema.org/draft/2020-12/schema",
  "title": "ratectl.TableState",
  "description": "Measured state of the three rate-table axes (1 = inner, 2 = middle, 3 = outer)",
  "type": "object",
  "properties": {
    "axes": {
      "type": "array",
      "minItems": 3,
      "maxItems": 3,
      "items": {
        "type": "object",
        "properties": {
          "axis": { "type": "integer", "minimum": 1, "maximum": 3 },
          "name": { "type": "string", "enum": ["inner", "middle", "outer"] },
          "position_deg": { "type": "number" },
          "rate_dps": { "type": "number" },
          "acceleration_dps2": { "type": "number" },
          "mode": { "type": "string", "enum": ["Off", "Position", "Rate"] },
          "interlock": { "type": "string", "enum": ["Open", "Close", "Fault"] }
        },
        "required": ["axis", "name", "position_deg", "rate_dps", "acceleration_dps2", "mode", "interlock"]
      }
    }
  },
  "required": ["axes"]
}"#;

pub const PROCEDURE_EVENT_SCHEMA: &str = r#"{
  "$schema": "https://json-schema.org/draft/2020-12/schema",
  "title": "ratectl.ProcedureEvent",
  "description": "A step of the calibration procedure starting, settling, dwelling, ending or being flagged",
  "type": "object",
  "properties": {
    "event": {
      "type": "string",
      "enum": ["run_start", "step_start", "settled", "dwell_start", "dwell_end", "step_flagged", "paused", "resumed", "run_end", "aborted"]
    },
    "step": { "type": "integer", "minimum": 0 },
    "kind": { "type": "string", "enum": ["static", "rate"] },
    "specific_force_g": { "type": "array", "items": { "type": "number" }, "minItems": 3, "maxItems": 3 },
    "angular_rate_dps": { "type": "array", "items": { "type": "number" }, "minItems": 3, "maxItems": 3 },
    "sample": { "type": "integer", "minimum": 0, "description": "unwrapped IMU sample counter" },
    "message": { "type": "string" }
  },
  "required": ["event", "step", "sample"]
}"#;
