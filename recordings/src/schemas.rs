//! JSON Schemas of the JSON channels, so Foxglove can show field names and types.

pub const TABLE_STATE_SCHEMA_NAME: &str = "ratectl.TableState";
pub const PROCEDURE_EVENT_SCHEMA_NAME: &str = "ratectl.ProcedureEvent";
pub const IMU_STATUS_SCHEMA_NAME: &str = "ratectl.ImuStatus";
pub const STEP_RESULT_SCHEMA_NAME: &str = "ratectl.StepResult";
pub const CALIBRATION_SCHEMA_NAME: &str = "ratectl.Calibration";

pub const STEP_RESULT_SCHEMA: &str = r#"{
  "$schema": "https://json-schema.org/draft/2020-12/schema",
  "title": "ratectl.StepResult",
  "description": "A step's dwell means against its reference inputs; written as the step ends, and again with the residual once the calibration is fitted (a step's last message is the one to read)",
  "type": "object",
  "properties": {
    "step": { "type": "integer", "minimum": 0 },
    "unit": { "type": "string", "description": "the fixture unit; absent for a single IMU" },
    "kind": { "type": "string", "enum": ["static", "rate"] },
    "sample": { "type": "integer", "minimum": 0, "description": "unwrapped IMU sample counter of the dwell's first sample" },
    "samples": { "type": "integer", "minimum": 0 },
    "specific_force_g": { "type": "array", "items": { "type": "number" }, "minItems": 3, "maxItems": 3 },
    "angular_rate_dps": { "type": "array", "items": { "type": "number" }, "minItems": 3, "maxItems": 3 },
    "mean_accel_g": { "type": "array", "items": { "type": "number" }, "minItems": 3, "maxItems": 3 },
    "mean_gyro_dps": { "type": "array", "items": { "type": "number" }, "minItems": 3, "maxItems": 3 },
    "error_accel_mg": { "type": "array", "items": { "type": "number" }, "minItems": 3, "maxItems": 3, "description": "raw mean less the reference" },
    "error_gyro_dps": { "type": "array", "items": { "type": "number" }, "minItems": 3, "maxItems": 3, "description": "raw mean less the reference" },
    "residual_accel_mg": { "type": "array", "items": { "type": "number" }, "minItems": 3, "maxItems": 3, "description": "compensated mean less the reference" },
    "residual_gyro_dps": { "type": "array", "items": { "type": "number" }, "minItems": 3, "maxItems": 3, "description": "compensated mean less the reference" }
  },
  "required": ["step", "kind", "sample", "samples", "specific_force_g", "angular_rate_dps", "mean_accel_g",
    "mean_gyro_dps", "error_accel_mg", "error_gyro_dps"]
}"#;

pub const CALIBRATION_SCHEMA: &str = r#"{
  "$schema": "https://json-schema.org/draft/2020-12/schema",
  "title": "ratectl.Calibration",
  "description": "The fitted calibration, with its σ: the same document as the calibration.json attachment (with `unit` for a fixture's unit)",
  "type": "object"
}"#;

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
  "description": "An event of the calibration run: a step starting, settling, dwelling, ending, flagged or measured again; a fixture unit, the temperature chamber, a pause, a re-mount by hand, the run's start and end",
  "type": "object",
  "properties": {
    "event": {
      "type": "string",
      "enum": [
        "run_start", "step_start", "settled", "dwell_start", "dwell_end", "step_flagged", "step_restart",
        "step_remeasure", "health_alarm", "unit_failed", "unit_dwell", "chamber_status", "chamber_set_point",
        "soak_start", "soak_end", "paused", "resumed", "run_end", "aborted", "operator_step", "remounted",
        "remount_refused"
      ]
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::EventKind;

    /// The schema's list of event kinds is the enum's, in its order: a kind the code can emit and the
    /// schema does not allow would make recordings that do not conform to their own schema.
    #[test]
    fn the_event_schema_lists_exactly_the_event_kinds() {
        let schema: serde_json::Value = serde_json::from_str(PROCEDURE_EVENT_SCHEMA).unwrap();
        let listed: Vec<&str> = schema["properties"]["event"]["enum"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_str().unwrap())
            .collect();
        let kinds: Vec<&str> = EventKind::ALL.iter().map(|k| k.as_str()).collect();
        assert_eq!(listed, kinds);
        for k in EventKind::ALL {
            // serde's spelling is the one the schema lists, both ways.
            assert_eq!(serde_json::to_value(k).unwrap(), k.as_str());
            assert_eq!(serde_json::from_value::<EventKind>(k.as_str().into()).unwrap(), k);
        }
        // ALL has every kind once: as_str is an exhaustive match, so a new kind needs a new name, and
        // a name missing from ALL (or twice in it) shows here.
        let mut names = kinds.clone();
        names.sort_unstable();
        names.dedup();
        assert_eq!(names.len(), EventKind::ALL.len());
    }

    #[test]
    fn the_embedded_schemas_are_json_with_their_titles() {
        for (name, schema) in [
            (TABLE_STATE_SCHEMA_NAME, TABLE_STATE_SCHEMA),
            (PROCEDURE_EVENT_SCHEMA_NAME, PROCEDURE_EVENT_SCHEMA),
            (IMU_STATUS_SCHEMA_NAME, IMU_STATUS_SCHEMA),
            (STEP_RESULT_SCHEMA_NAME, STEP_RESULT_SCHEMA),
            (CALIBRATION_SCHEMA_NAME, CALIBRATION_SCHEMA),
        ] {
            let v: serde_json::Value = serde_json::from_str(schema).unwrap();
            assert_eq!(v["title"], name);
        }
    }
}
