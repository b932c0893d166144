//! The Navigator calls the tests make, each carrying the `x-episode-id` header (when there
//! is an id) as the CLI client does.

use tonic::Status;
use vln_api::{
    EndEpisodeRequest, Observation, StartEpisodeRequest, StartEpisodeResponse, StepRequest,
    StepResponse,
};
use vln_client::rpc::{with_episode_header, Client};

/// A StartEpisode with instruction text and a client-chosen id.
pub fn text_request(instruction: &str, id: &str) -> StartEpisodeRequest {
    StartEpisodeRequest {
        episode_id: id.into(),
        instruction: instruction.into(),
        ..Default::default()
    }
}

/// StartEpisode.
pub async fn start(
    client: &mut Client,
    req: StartEpisodeRequest,
) -> Result<StartEpisodeResponse, Status> {
    let id = req.episode_id.clone();
    let reply = if id.is_empty() {
        client.start_episode(req).await?
    } else {
        client.start_episode(with_episode_header(req, &id)).await?
    };
    Ok(reply.into_inner())
}

/// StartEpisode of episode `id` with instruction text.
pub async fn start_text(
    client: &mut Client,
    id: &str,
    text: &str,
) -> Result<StartEpisodeResponse, Status> {
    start(client, text_request(text, id)).await
}

/// A Step request: step number `number` (0: unchecked), without attention weights.
pub fn step_request(id: &str, number: u32, obs: &Observation) -> StepRequest {
    StepRequest {
        episode_id: id.into(),
        observation: Some(obs.clone()),
        return_attention: false,
        step: number,
    }
}

/// Sends a Step request.
pub async fn send_step(client: &mut Client, req: StepRequest) -> Result<StepResponse, Status> {
    let id = req.episode_id.clone();
    let reply = if id.is_empty() {
        client.step(req).await?
    } else {
        client.step(with_episode_header(req, &id)).await?
    };
    Ok(reply.into_inner())
}

/// An unchecked Step of episode `id` with `obs`.
pub async fn step(
    client: &mut Client,
    id: &str,
    obs: &Observation,
) -> Result<StepResponse, Status> {
    send_step(client, step_request(id, 0, obs)).await
}

/// EndEpisode; the steps the episode took.
pub async fn end(client: &mut Client, id: &str) -> Result<u32, Status> {
    let req = EndEpisodeRequest {
        episode_id: id.into(),
    };
    Ok(client
        .end_episode(with_episode_header(req, id))
        .await?
        .into_inner()
        .steps)
}
