//! The services' codec: prost's, except that a message that does not decode
//! is the caller's error (`INVALID_ARGUMENT`), not the server's (tonic-prost
//! answers `INTERNAL`, which tells a vehicle to retry what can never work and
//! pages an operator for a client's bug).

use std::marker::PhantomData;

use tonic::codec::{BufferSettings, Codec, DecodeBuf, Decoder};
use tonic::{Code, Status};
use tonic_prost::{ProstCodec, ProstDecoder};

/// prost's codec with decode errors reported as `INVALID_ARGUMENT`.
#[derive(Debug, Clone)]
pub struct CallerCodec<T, U> {
    inner: ProstCodec<T, U>,
}

impl<T, U> Default for CallerCodec<T, U> {
    fn default() -> Self {
        CallerCodec { inner: ProstCodec::default() }
    }
}

impl<T, U> Codec for CallerCodec<T, U>
where
    T: prost::Message + Send + 'static,
    U: prost::Message + Default + Send + 'static,
{
    type Encode = T;
    type Decode = U;
    type Encoder = <ProstCodec<T, U> as Codec>::Encoder;
    type Decoder = CallerDecoder<U>;

    fn encoder(&mut self) -> Self::Encoder {
        self.inner.encoder()
    }

    fn decoder(&mut self) -> Self::Decoder {
        CallerDecoder { inner: self.inner.decoder(), _pd: PhantomData }
    }
}

/// prost's decoder, its failures re-coded.
#[derive(Debug)]
pub struct CallerDecoder<U> {
    inner: ProstDecoder<U>,
    _pd: PhantomData<U>,
}

impl<U: prost::Message + Default> Decoder for CallerDecoder<U> {
    type Item = U;
    type Error = Status;

    fn decode(&mut self, src: &mut DecodeBuf<'_>) -> Result<Option<U>, Status> {
        self.inner.decode(src).map_err(|e| match e.code() {
            Code::Internal => Status::invalid_argument(format!("the request message does not decode: {}", e.message())),
            _ => e,
        })
    }

    fn buffer_settings(&self) -> BufferSettings {
        self.inner.buffer_settings()
    }
}
