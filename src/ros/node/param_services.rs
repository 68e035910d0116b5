//! `ros2 param`'s six services (rcl_interfaces), answered by the node itself on the reader
//! thread instead of ros2-client's spinner: ros2-client answers `describe_parameters` with a
//! placeholder description, no range and never read-only, while these descriptors carry the
//! declaration's description, its range from `crate::ranges` and `read_only` for start-up
//! parameters. Values still live in ros2-client's parameter store (`Node::get_parameter` /
//! `set_parameter`, which run the node's validator and publish `/parameter_events`).

use crate::ros::params::{self, Bounds, Change};
use ros2_client::dds::rustdds::mio1;
use ros2_client::parameters::{raw, Parameter, ParameterValue};
use ros2_client::rcl_interfaces::*;
use ros2_client::{Message, Node, Server, ServiceTypeName};

/// rcl_interfaces' ParameterType ids.
fn type_id(v: &ParameterValue) -> u8 {
    ParameterValue::to_parameter_type_raw(v)
}

/// The descriptor `ros2 param describe` shows for `name` (holding `value`).
pub fn descriptor(name: &str, value: Option<&ParameterValue>) -> raw::ParameterDescriptor {
    let decls = params::declarations();
    let decl = decls.iter().find(|d| d.name == name);
    let (mut integer_range, mut floating_point_range) = (vec![], vec![]);
    match params::bounds(name) {
        Some(Bounds::Count(c)) => integer_range.push(raw::IntegerRange {
            from_value: c.min as i64,
            to_value: c.max.min(i64::MAX as u64) as i64,
            step: if c.multiple_of > 1 {
                c.multiple_of as i64
            } else {
                0
            },
        }),
        Some(Bounds::Real(r)) => floating_point_range.push(raw::FloatingPointRange {
            from_value: r.min,
            to_value: r.max,
            step: 0.0,
        }),
        None => {}
    }
    let additional_constraints = match params::bounds(name) {
        Some(Bounds::Count(c)) if name == "model.input_width" => {
            format!("0 (the model's own) or {}: {}", c.describe(), c.why)
        }
        Some(Bounds::Count(c)) => format!("{}: {}", c.describe(), c.why),
        Some(Bounds::Real(r)) => format!("{}: {}", r.describe(), r.why),
        None if name == "confidence_threshold" => crate::pipeline::ConfidenceFilter::describe(),
        None => String::new(),
    };
    // model.input_width's 0 lies outside the range; a range tools would enforce would refuse
    // it, so that one is described in words only.
    if name == "model.input_width" {
        integer_range.clear();
    }
    let (description, read_only) = match (decl, name) {
        (Some(d), _) => (d.description.to_string(), d.change == Change::Startup),
        (None, _) => ("not declared by this node".to_string(), true),
    };
    raw::ParameterDescriptor {
        name: name.to_string(),
        r#type: value.map(type_id).unwrap_or(0),
        description,
        additional_constraints,
        read_only,
        dynamic_typing: false,
        integer_range,
        floating_point_range,
    }
}

/// rclcpp's `list_parameters`: with no prefixes, the names with fewer than `depth` dots
/// (`depth` 0: all); else those equal to a prefix or under `prefix.` within `depth` levels.
/// `prefixes` of the result are the distinct namespaces of the listed names.
pub fn list(names: &[String], prefixes: &[String], depth: u64) -> ListParametersResult {
    let within = |rest: &str| depth == 0 || (rest.matches('.').count() as u64) < depth;
    let mut out: Vec<String> = names
        .iter()
        .filter(|n| {
            if prefixes.is_empty() {
                within(n)
            } else {
                prefixes.iter().any(|p| {
                    *n == p
                        || n.strip_prefix(p.as_str())
                            .and_then(|r| r.strip_prefix('.'))
                            .is_some_and(within)
                })
            }
        })
        .cloned()
        .collect();
    out.sort();
    let mut ns: Vec<String> = out
        .iter()
        .filter_map(|n| n.rsplit_once('.').map(|(p, _)| p.to_string()))
        .collect();
    ns.sort();
    ns.dedup();
    ListParametersResult {
        names: out,
        prefixes: ns,
    }
}

fn server<Req: Message + Clone + 'static, Resp: Message + 'static>(
    node: &mut Node,
    fqn: &str,
    name: &str,
    ty: &str,
) -> anyhow::Result<Server<Req, Resp>> {
    let full = format!("{}/{name}", fqn.trim_end_matches('/'));
    super::services::server(node, &full, ServiceTypeName::new("rcl_interfaces", ty))
}

pub(super) struct ParamServices {
    get: Server<GetParametersRequest, GetParametersResponse>,
    types: Server<GetParameterTypesRequest, GetParameterTypesResponse>,
    set: Server<SetParametersRequest, SetParametersResponse>,
    set_atomically: Server<SetParametersRequest, SetParametersAtomicallyResponse>,
    list: Server<ListParametersRequest, ListParametersResponse>,
    describe: Server<DescribeParametersRequest, DescribeParametersResponse>,
}

impl ParamServices {
    pub(super) fn new(node: &mut Node, fqn: &str) -> anyhow::Result<Self> {
        Ok(ParamServices {
            get: server(node, fqn, "get_parameters", "GetParameters")?,
            types: server(node, fqn, "get_parameter_types", "GetParameterTypes")?,
            set: server(node, fqn, "set_parameters", "SetParameters")?,
            set_atomically: server(
                node,
                fqn,
                "set_parameters_atomically",
                "SetParametersAtomically",
            )?,
            list: server(node, fqn, "list_parameters", "ListParameters")?,
            describe: server(node, fqn, "describe_parameters", "DescribeParameters")?,
        })
    }

    /// Registers the servers on `poll` (tokens from 32).
    pub(super) fn register(&mut self, poll: &mio1::Poll) -> std::io::Result<()> {
        let r = poll.registry();
        let i = mio1::Interest::READABLE;
        r.register(&mut self.get, mio1::Token(32), i)?;
        r.register(&mut self.types, mio1::Token(33), i)?;
        r.register(&mut self.set, mio1::Token(34), i)?;
        r.register(&mut self.set_atomically, mio1::Token(35), i)?;
        r.register(&mut self.list, mio1::Token(36), i)?;
        r.register(&mut self.describe, mio1::Token(37), i)?;
        Ok(())
    }

    /// Answers every waiting request.
    pub(super) fn serve(&self, node: &Node) {
        use super::services::answer;
        answer(&self.get, "~/get_parameters", |req| GetParametersResponse {
            values: req
                .names
                .iter()
                .map(|n| {
                    raw::ParameterValue::from(
                        node.get_parameter(n).unwrap_or(ParameterValue::NotSet),
                    )
                })
                .collect(),
        });
        answer(&self.types, "~/get_parameter_types", |req| {
            GetParameterTypesResponse {
                values: req
                    .names
                    .iter()
                    .map(|n| node.get_parameter(n).as_ref().map(type_id).unwrap_or(0))
                    .collect(),
            }
        });
        answer(&self.set, "~/set_parameters", |req| SetParametersResponse {
            results: req
                .parameter
                .into_iter()
                .map(|p| {
                    let Parameter { name, value } = Parameter::from(p);
                    let value = params::stored_form(&name, value);
                    result(node.set_parameter(&name, value))
                })
                .collect(),
        });
        answer(&self.set_atomically, "~/set_parameters_atomically", |req| {
            let ps: Vec<Parameter> = req.parameter.into_iter().map(Parameter::from).collect();
            // All or none: every value is checked before any is set.
            let check = ps.iter().try_for_each(|p| {
                if !node.has_parameter(&p.name) {
                    return Err(format!(
                        "parameter {:?} is not declared by this node",
                        p.name
                    ));
                }
                let decls = params::declarations();
                if decls
                    .iter()
                    .any(|d| d.name == p.name && d.change == Change::Startup)
                {
                    return Err(format!(
                        "parameter {} is fixed at start-up; restart the node to change it",
                        p.name
                    ));
                }
                params::validate(&p.name, &p.value).map(|_| ())
            });
            let r = check.and_then(|()| {
                ps.into_iter().try_for_each(|p| {
                    let value = params::stored_form(&p.name, p.value);
                    node.set_parameter(&p.name, value)
                })
            });
            SetParametersAtomicallyResponse { result: result(r) }
        });
        answer(&self.list, "~/list_parameters", |req| {
            ListParametersResponse {
                result: list(&node.list_parameters(), &req.prefixes, req.depth),
            }
        });
        answer(&self.describe, "~/describe_parameters", |req| {
            DescribeParametersResponse {
                values: req
                    .names
                    .iter()
                    .map(|n| descriptor(n, node.get_parameter(n).as_ref()))
                    .collect(),
            }
        });
    }
}

fn result(r: Result<(), String>) -> raw::SetParametersResult {
    match r {
        Ok(()) => raw::SetParametersResult {
            successful: true,
            reason: String::new(),
        },
        Err(reason) => raw::SetParametersResult {
            successful: false,
            reason,
        },
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn descriptors_carry_description_range_and_read_only() {
        let d = descriptor("window_size", Some(&ParameterValue::Integer(8)));
        assert!(
            d.description.starts_with("frames per window"),
            "{}",
            d.description
        );
        assert!(!d.read_only);
        assert_eq!(d.r#type, 2);
        let r = &d.integer_range[0];
        let w = crate::ranges::WINDOW;
        assert_eq!(
            (r.from_value, r.to_value, r.step),
            (w.min as i64, w.max as i64, 0)
        );
        let d = descriptor("sync_slop", Some(&ParameterValue::Double(0.02)));
        assert!(d.read_only, "start-up parameters are read-only");
        assert_eq!(d.floating_point_range[0].to_value, 10.0);
        assert!(
            d.additional_constraints.contains("0..=10"),
            "{}",
            d.additional_constraints
        );
        let d = descriptor("model.input_width", Some(&ParameterValue::Integer(0)));
        assert!(d.integer_range.is_empty());
        assert!(
            d.additional_constraints.contains("multiple of 14"),
            "{}",
            d.additional_constraints
        );
        let d = descriptor("device", Some(&ParameterValue::String("cpu".into())));
        assert!(d.integer_range.is_empty() && d.floating_point_range.is_empty());
        assert_eq!(d.r#type, 4);
    }

    #[test]
    fn list_follows_rclcpp() {
        let names: Vec<String> = ["a", "model.weights", "model.config", "ipc.enable", "x.y.z"]
            .map(String::from)
            .to_vec();
        let all = list(&names, &[], 0);
        assert_eq!(all.names.len(), 5);
        assert_eq!(all.prefixes, ["ipc", "model", "x.y"]);
        assert_eq!(list(&names, &[], 1).names, ["a"]);
        let m = list(&names, &["model".into()], 0);
        assert_eq!(m.names, ["model.config", "model.weights"]);
        assert_eq!(list(&names, &["x".into()], 1).names, Vec::<String>::new());
        assert_eq!(list(&names, &["x".into()], 2).names, ["x.y.z"]);
    }
}
